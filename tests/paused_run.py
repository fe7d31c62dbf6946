"""Run ``python -m MODULE ARGS`` or ``python -c CODE ARGS`` with a pause after every atomic
file replacement (``os.replace``: checkpoints, sweep chunks, run markers).

The kill tests SIGKILL a run ``delay`` s (< ``PAUSE``) after it has written a progress file.
Without the pause a tiny run can write its remaining files and finish inside that delay, so the
kill would not land (seen on CI: the second of two kills found the sweep already done). The
pause changes only timing, never what is written, so results stay comparable bit for bit with
an unpaused run.
"""

import os
import runpy
import sys
import time

PAUSE = float(os.environ.get("QCAR_JAX_TEST_PAUSE_S", "0.6"))
_replace = os.replace


def _paused_replace(src, dst, *args, **kwargs):
    _replace(src, dst, *args, **kwargs)
    time.sleep(PAUSE)


os.replace = _paused_replace

if __name__ == "__main__":
    mode, target, *rest = sys.argv[1:]
    if mode == "-m":
        sys.argv = [target, *rest]
        runpy.run_module(target, run_name="__main__", alter_sys=True)
    elif mode == "-c":
        sys.argv = ["-c", *rest]
        exec(compile(target, "<string>", "exec"), {"__name__": "__main__"})
    else:
        raise SystemExit(f"usage: paused_run.py -m MODULE ARGS | -c CODE ARGS (got {mode!r})")
