"""controller.job_thread: the cell's jobs run one after another on one long-lived thread."""
import threading

import pytest

from controller.job_thread import JobThread


def test_jobs_run_in_order_on_one_thread_and_busy_until_the_last_returns():
    jobs = JobThread("t")
    gate, seen = threading.Event(), []
    jobs.submit(lambda: (gate.wait(5.0), seen.append(threading.get_ident())))
    jobs.submit(lambda: seen.append(threading.get_ident()))
    assert jobs.busy() and not jobs.join(0.05)  # the first job holds the thread: both pending
    gate.set()
    assert jobs.join(5.0) and not jobs.busy()
    assert len(seen) == 2 and seen[0] == seen[1] != threading.get_ident()
    jobs.submit(lambda: seen.append(threading.get_ident()))
    assert jobs.join(5.0) and seen[2] == seen[0]  # the same thread again: no thread per job
    jobs.close()


def test_a_failing_job_is_logged_and_the_next_one_runs(caplog):
    jobs = JobThread("t")
    ran = []
    jobs.submit(lambda: 1 / 0)
    jobs.submit(lambda: ran.append(jobs.is_current()))
    assert jobs.join(5.0)
    assert ran == [True] and not jobs.is_current()
    assert "t: job failed" in caplog.text and "ZeroDivisionError" in caplog.text
    jobs.close()
    with pytest.raises(RuntimeError, match="closed"):
        jobs.submit(lambda: None)


def test_close_without_a_job_and_join_when_idle():
    jobs = JobThread("t")
    assert jobs.join(0.0) and not jobs.busy()
    jobs.close()


def test_started_ahead_the_thread_is_the_one_jobs_run_on():
    jobs = JobThread("t-started")
    jobs.start()
    started = [t for t in threading.enumerate() if t.name == "t-started"]
    seen = []
    jobs.submit(lambda: seen.append(threading.current_thread()))
    assert jobs.join(5.0) and seen == started
    jobs.close()
