"""Ctrl-C and SIGTERM, sent for real: training checkpoints the finished step and says how to resume,
demos leave no partial dataset, rollout writes nothing; each ends with one line and no traceback."""

import glob
import json
import os
import signal
import subprocess
import sys
import time

import pytest

from foarjax.runs.checkpoint import list_checkpoints
from foarjax.common.interrupts import Interrupted, StopRequests, exit_code, raise_on_signals


def test_stop_requests_records_then_stops_at_once():
    before = signal.getsignal(signal.SIGTERM)
    with StopRequests() as stop:
        assert not stop.requested
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.requested and stop.signum == signal.SIGTERM
        with pytest.raises(Interrupted, match="again"):
            os.kill(os.getpid(), signal.SIGINT)
    assert signal.getsignal(signal.SIGTERM) is before  # restored


def test_raise_on_signals_raises_where_the_program_is():
    with pytest.raises(Interrupted) as info:
        with raise_on_signals():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(5)  # never reached: the handler raises first
    assert info.value.signum == signal.SIGINT and exit_code(signal.SIGINT) == 130


def test_a_signal_swallowed_by_a_finalizer_is_raised_at_the_next_safe_point():
    """Python ignores an exception raised in a finalizer ("Exception ignored in ..."): the signal stays
    pending and raise_if_interrupted() raises it again; outside the context nothing is pending."""
    import weakref

    from foarjax.common.interrupts import raise_if_interrupted

    class Thing:
        pass

    with pytest.raises(Interrupted) as info:
        with raise_on_signals():
            thing = Thing()
            weakref.finalize(thing, lambda: os.kill(os.getpid(), signal.SIGINT))
            del thing  # the finalizer runs: the handler's raise is swallowed there
            raise_if_interrupted()  # ... and raised here
    assert info.value.signum == signal.SIGINT
    raise_if_interrupted()  # the context has exited: nothing pending


@pytest.fixture(scope="module")
def dataset(short_wipe_demos):
    return short_wipe_demos


def _start(args, cwd):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", *args], cwd=cwd, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _wait_for(condition, proc, timeout=300.0):
    start = time.monotonic()
    while not condition():
        if proc.poll() is not None:
            out, err = proc.communicate()
            raise AssertionError(f"the command ended (rc {proc.returncode}) before the signal:\n{out}\n{err}")
        if time.monotonic() - start > timeout:
            proc.kill()
            raise AssertionError("timed out waiting for the command to get going")
        time.sleep(0.2)


def _metric_steps(run):
    path = os.path.join(run, "metrics.jsonl")
    if not os.path.exists(path):
        return []
    with open(path) as f:
        return [json.loads(line)["step"] for line in f if line.strip().endswith("}")]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_training_checkpoints_the_step_and_says_how_to_resume(dataset, tmp_path, sig):
    run = str(tmp_path / "run")
    proc = _start(["foarjax.train", "--task", "wipe", "--policy", "rise", "--preset", "tiny", "--obs", "state",
                   "--data", dataset, "--out", run, "--steps", "100000", "--log-every", "1",
                   "--ckpt-every", "100000", "--quiet"], tmp_path)
    _wait_for(lambda: len(_metric_steps(run)) >= 3, proc)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + sig, err
    assert "Traceback" not in err
    line = [x for x in err.splitlines() if x.startswith("foarjax.train:")]
    assert len(line) == 1 and f"interrupted by {signal.Signals(sig).name} at step" in line[0]
    assert f"python -m foarjax.train --out {run} --resume" in line[0]
    steps = _metric_steps(run)
    saved = list_checkpoints(os.path.join(run, "checkpoints"))
    assert saved and saved[-1][0] == steps[-1]  # the finished step, checkpointed (no checkpoint was due)
    assert f"at step {steps[-1]} of" in line[0]
    # it resumes from there
    resumed = subprocess.run([sys.executable, "-m", "foarjax.train", "--out", run, "--resume",
                              "--steps", str(steps[-1] + 1), "--quiet"], cwd=tmp_path, capture_output=True,
                             text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert list_checkpoints(os.path.join(run, "checkpoints"))[-1][0] == steps[-1] + 1


def test_interrupted_demos_leave_nothing_behind(tmp_path):
    out = str(tmp_path / "demos")
    proc = _start(["foarjax.demos", "--task", "wipe", "--num", "400", "--batch", "2", "--max-steps", "6",
                   "--no-render", "--seed", "5", "--out", out, "--quiet"], tmp_path)
    _wait_for(lambda: glob.glob(out + ".tmp-*/*.npy"), proc)
    time.sleep(1.0)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    assert "Traceback" not in err and "no dataset written" in err
    assert not os.path.exists(out) and not glob.glob(out + ".tmp-*")


def test_interrupted_rollout_writes_nothing(dataset, tmp_path):
    run = str(tmp_path / "run")
    trained = subprocess.run([sys.executable, "-m", "foarjax.train", "--task", "wipe", "--policy", "rise",
                              "--preset", "tiny", "--obs", "state", "--data", dataset, "--out", run, "--steps", "1",
                              "--quiet"], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert trained.returncode == 0, trained.stderr
    out = str(tmp_path / "eval")
    proc = _start(["foarjax.rollout", "--ckpt", run, "--episodes", "400", "--batch", "2", "--out", out,
                   "--videos", "0"], tmp_path)
    _wait_for(lambda: False if proc.stdout is None else "rollout" in _peek_stderr(proc), proc)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "no metrics written" in err
    assert not os.path.exists(out)


def _peek_stderr(proc, _seen={}):
    """What the process wrote to stderr so far (the progress bar), read without blocking."""
    import select

    buf = _seen.setdefault(proc.pid, [])
    while select.select([proc.stderr], [], [], 0)[0]:
        chunk = os.read(proc.stderr.fileno(), 4096).decode(errors="replace")
        if not chunk:
            break
        buf.append(chunk)
    return "".join(buf)
