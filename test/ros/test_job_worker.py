"""The robot nodes' worker thread: jobs one at a time, results handed back, a clean stop."""

import threading

import pytest

from ctrl_world_ros.ros.job_worker import JobWorker


def _worker(done=None, stopped=None):
    return JobWorker('test_worker', done or (lambda: None), stopped or (lambda: None))


def test_jobs_run_in_one_thread_in_order_and_call_returns_the_result():
    ran, threads = [], set()
    worker = _worker()
    worker.start()
    for number in range(3):
        worker.submit(lambda number=number: (ran.append(number),
                                             threads.add(threading.get_ident())))
    assert worker.call(lambda: 'result') == 'result'
    assert ran == [0, 1, 2] and len(threads) == 1
    assert threading.get_ident() not in threads
    assert worker.stop(5.0)


def test_a_job_that_raises_hands_its_exception_to_the_caller_and_the_worker_goes_on():
    done = []
    worker = _worker(done=lambda: done.append(True))
    worker.start()

    def fail():
        raise ValueError('bad job')

    with pytest.raises(ValueError, match='bad job'):
        worker.call(fail)
    worker.submit(fail)
    assert worker.call(lambda: 2) == 2
    assert len(done) == 3
    assert worker.stop(5.0)


def test_stop_runs_the_last_act_and_a_call_after_it_is_refused():
    stopped = []
    worker = _worker(stopped=lambda: stopped.append(threading.get_ident()))
    assert not worker.alive and worker.stop(0.1)  # never started: nothing to stop
    worker.start()
    assert worker.alive
    assert worker.stop(5.0)
    assert not worker.alive and len(stopped) == 1
    with pytest.raises(RuntimeError, match='shutting down'):
        worker.call(lambda: None)


def test_a_busy_job_makes_stop_give_up_after_the_timeout():
    release = threading.Event()
    worker = _worker()
    worker.start()
    worker.submit(release.wait)
    assert not worker.stop(0.2)
    release.set()
    assert worker.stop(5.0)
