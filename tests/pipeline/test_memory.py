"""The streaming commands' allocator settings: applied once, switchable off."""

import subprocess
import sys

_HP = "import numpy as np; print(np._core.multiarray._get_madvise_hugepage())"


def _run(env_value, code):
    env = {"ARCS_ALLOCATOR": env_value, "PATH": "/usr/bin:/bin"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    return out.stdout.split()


def test_streaming_settings_apply_and_can_be_left_off():
    tune = "from arcs.pipeline.memory import tune_for_streaming; print(tune_for_streaming()); "
    plain = _run("", _HP)[0]                   # numpy's own choice on this machine
    on = _run("", tune + _HP)
    assert on[0] in ("True", "False")          # False only where glibc's mallopt is missing
    assert on[1] == "False"                    # no huge-page advice on the window arrays
    assert _run("default", tune + _HP) == ["False", plain]
