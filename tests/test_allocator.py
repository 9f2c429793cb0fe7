"""The allocator setting: applied on glibc, left alone when switched off or set by the user."""
import os
import platform
import subprocess
import sys

import pytest

PROBE = "from pointvotenet.allocator import keep_freed_memory as k; print(k(), k())"
GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"


def _probe(**env: str) -> str:
    clean = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_") and k != "GLIBC_TUNABLES"}
    clean.pop("POINTVOTENET_KEEP_FREED_MEMORY", None)
    out = subprocess.run([sys.executable, "-c", PROBE], env={**clean, **env}, capture_output=True, text=True, check=True)
    return out.stdout.strip()


@pytest.mark.skipif(not GLIBC, reason="mallopt is glibc's")
def test_applied_once_on_glibc():
    assert _probe() == "True True"


def test_switched_off_by_the_environment():
    assert _probe(POINTVOTENET_KEEP_FREED_MEMORY="0") == "False False"


def test_left_to_the_users_own_malloc_settings():
    assert _probe(MALLOC_ARENA_MAX="2") == "False False"
    assert _probe(GLIBC_TUNABLES="glibc.malloc.trim_threshold=1000000") == "False False"
