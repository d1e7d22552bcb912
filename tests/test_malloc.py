import subprocess
import sys

import pytest

from torchrl_sors.trainer.malloc import keep_freed_memory

# A child process allocates, touches and frees a 64 MiB tensor, then reports how much of it is
# still resident: glibc unmaps it on free by default, and keeps it mapped after keep_freed_memory.
CHILD = """
import sys, torch
from torchrl_sors.trainer.malloc import keep_freed_memory
if sys.argv[1] == "keep":
    assert keep_freed_memory()
def rss_mib():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 2**20
before = rss_mib()
x = torch.ones(16 * 2**20)
del x
print(rss_mib() - before)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt")
def test_freed_arrays_stay_resident_only_with_keep_freed_memory():
    kept = {}
    for mode in ("default", "keep"):
        out = subprocess.run([sys.executable, "-c", CHILD, mode], capture_output=True, text=True, check=True)
        kept[mode] = float(out.stdout.split()[-1])
    assert kept["default"] < 8, kept
    assert kept["keep"] > 56, kept


def test_bad_thresholds_are_named():
    with pytest.raises(ValueError, match="mmap_threshold_mib=0"):
        keep_freed_memory(mmap_threshold_mib=0)
    with pytest.raises(ValueError, match="trim_threshold_mib=4096"):
        keep_freed_memory(trim_threshold_mib=4096)
