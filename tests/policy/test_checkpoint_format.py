"""The robot side loads a policy without Lightning: the checkpoint format lives in fmvla.policy.checkpoint."""

from __future__ import annotations

import subprocess
import sys


def test_the_policy_runtime_and_server_import_without_lightning():
    code = ("import sys, fmvla.policy.runtime, fmvla.serve.server; "
            "print(sorted({m.split('.')[0] for m in sys.modules if m.split('.')[0] in ('lightning', 'pytorch_lightning')}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
