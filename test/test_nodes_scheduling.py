"""
Realtime scheduling of the servo processes (``realtime_priority``).

The helpers change the scheduling of every thread of the process they run in, so
each case runs in a child Python process of its own (no DDS involved).
"""

import json
import os
import subprocess
import sys
import textwrap

import pytest

CHILD = textwrap.dedent("""
    import json, os, threading, types
    from wirebonder_ff.nodes.executors import normal_scheduling, realtime_scheduling

    warnings = []
    logger = types.SimpleNamespace(warning=warnings.append)
    node = types.SimpleNamespace(get_logger=lambda: logger)
    helper = threading.Thread(target=lambda: stop.wait())  # a thread that exists before
    stop = threading.Event()
    helper.start()
    result = {'status': realtime_scheduling(node, PRIORITY), 'warnings': warnings}
    result['threads'] = sorted({os.sched_getscheduler(int(t))
                                for t in os.listdir('/proc/self/task')})
    later = {}

    def background():
        later['inherited'] = os.sched_getscheduler(0)
        normal_scheduling()
        later['after'] = os.sched_getscheduler(0)

    t = threading.Thread(target=background)
    t.start()
    t.join()
    stop.set()
    helper.join()
    result.update(later)
    print(json.dumps(result))
""")


def _run(priority):
    code = CHILD.replace('PRIORITY', str(priority))
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=60, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_priority_zero_leaves_the_normal_scheduler():
    result = _run(0)
    assert result['status'] == 'SCHED_OTHER'
    assert result['threads'] == [os.SCHED_OTHER]
    assert result['warnings'] == []


@pytest.mark.parametrize('priority', [10, 50])
def test_fifo_for_every_thread_or_a_clear_refusal(priority):
    result = _run(priority)
    if result['status'] == f'SCHED_FIFO {priority}':
        # Every thread, also one started before; a thread started later inherits it,
        # and the learner's thread gives it up.
        assert result['threads'] == [os.SCHED_FIFO]
        assert result['inherited'] == os.SCHED_FIFO
        assert result['after'] == os.SCHED_OTHER
        assert result['warnings'] == []
    else:  # no CAP_SYS_NICE: the process runs on, and says why
        assert result['status'].startswith(f'SCHED_OTHER (SCHED_FIFO {priority} refused: ')
        assert result['threads'] == [os.SCHED_OTHER]
        assert len(result['warnings']) == 1 and 'realtime_priority' in result['warnings'][0]
