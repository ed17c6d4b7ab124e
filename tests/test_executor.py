"""The executor's Ctrl-C rule: workers never see SIGINT, and the parent never loses one."""

from __future__ import annotations

import os
import signal

import pytest

from cegt.experiments import executor


def _mask() -> set:
    return set(signal.pthread_sigmask(signal.SIG_BLOCK, []))


def test_an_interrupt_while_workers_start_is_raised_not_lost():
    """A Ctrl-C that arrives while the workers are being started (SIGINT held) is raised as soon
    as the workers are up: with SIG_IGN there, it was dropped and the job ran on."""
    with pytest.raises(KeyboardInterrupt):
        with executor._sigint_held():
            os.kill(os.getpid(), signal.SIGINT)
    assert signal.SIGINT not in _mask()


def test_workers_start_with_sigint_blocked_and_survive_it():
    results = executor.map_tasks(_worker_mask_after_sigint, [(), ()], workers=2)
    assert all(signal.SIGINT in mask for mask in results)


def _worker_mask_after_sigint() -> set:
    os.kill(os.getpid(), signal.SIGINT)  # would end a worker that could see it
    return _mask()
