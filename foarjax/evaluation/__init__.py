"""Evaluation: closed-loop rollouts of a policy, open-loop errors, statistics, reports."""
