"""Evaluation: closed-loop rollouts of a policy, open-loop errors, statistics, reports.

``observe`` / ``act`` / ``next_target`` (``foarjax.evaluation.interface``) connect a task to a policy in
either direction; the closed loop (``closed_loop``) is built from them."""

from foarjax.evaluation.interface import (FTHistory, Observed, act, chunk_to_world, next_target, observe, start_ft,
                                          update_ft, world_to_chunk)
