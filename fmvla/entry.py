"""What the entry points (train.py, generate.py, eval.py) share: known errors as one clear line.

A bad dataset, a bad config value or a missing file is the user's to fix, and the message already
names the file, key or field; Hydra would print it as the last line of a long traceback. The
traceback is still there with HYDRA_FULL_ERROR=1 (Hydra's own switch) or FMVLA_DEBUG=1.
"""

from __future__ import annotations

import functools
import os
import sys

# errors whose message names what to fix (fmvla raises these for bad data, config values and paths)
KNOWN_ERRORS = (ValueError, KeyError, FileNotFoundError, FileExistsError, NotADirectoryError, IsADirectoryError)
EXIT_KNOWN_ERROR = 2
EXIT_INTERRUPTED = 130  # the shell's convention for SIGINT


def _debugging() -> bool:
    return any(os.environ.get(k, "") not in ("", "0") for k in ("HYDRA_FULL_ERROR", "FMVLA_DEBUG"))


def report_known_errors(fn):
    """Wrap a Hydra task function: a known error prints `error: <message>` on one line and exits 2; Ctrl-C
    prints one line and exits 130 (the work it interrupted writes through temp files and renames, so it
    leaves nothing half-written)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except KeyboardInterrupt:
            if _debugging():
                raise
            print("interrupted (Ctrl-C): everything finished so far is kept; run the same command again to "
                  "continue", file=sys.stderr, flush=True)
            sys.exit(EXIT_INTERRUPTED)
        except KNOWN_ERRORS as e:
            if _debugging():
                raise
            message = e.args[0] if isinstance(e, KeyError) and e.args else e
            print(f"error: {message}  (traceback: HYDRA_FULL_ERROR=1)", file=sys.stderr, flush=True)
            sys.exit(EXIT_KNOWN_ERROR)

    return wrapper
