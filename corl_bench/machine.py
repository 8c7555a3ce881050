"""What machine and code this is: the CPU's model name, its vector instruction sets and whether it
has bf16 instructions (read from Linux's /proc/cpuinfo; elsewhere the model falls back to
`platform` and the rest is unknown), and the git revision of the checkout (recorded with runs and
datasets)."""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path


def _cpuinfo_line(prefix: str) -> str | None:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(prefix):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


def cpu_model() -> str:
    """The CPU's model name (Linux /proc/cpuinfo; else `platform.processor()`)."""
    return _cpuinfo_line("model name") or platform.processor() or platform.machine()


#: The instruction-set flags that decide which float kernels torch and oneDNN pick, and so the last
#: bits of a result: one model name covers CPUs with and without them (an "AMD EPYC" with AVX2 only
#: and one with AVX-512 and bf16 have both been seen).
VECTOR_FLAGS = ("avx2", "avx512f", "avx512_vnni", "avx512_bf16", "avx512_fp16", "amx_bf16")


def vector_isa(flags: str | None) -> str | None:
    """The flags among `VECTOR_FLAGS` in a /proc/cpuinfo `flags` line, '+'-joined in that order
    ('avx2', 'avx2+avx512f+avx512_vnni+avx512_bf16'; '' for none); None for no line."""
    if flags is None:
        return None
    have = set(flags.split())
    return "+".join(f for f in VECTOR_FLAGS if f in have)


def cpu_vector_isa() -> str | None:
    """This CPU's `vector_isa` (None where its flags cannot be read)."""
    return vector_isa(_cpuinfo_line("flags"))


def cpu_bf16_instructions() -> bool | None:
    """True/False if the Linux CPU flags say whether bf16 instructions exist; None if unknown."""
    isa = cpu_vector_isa()
    return None if isa is None else bool(set(isa.split("+")) & {"avx512_bf16", "amx_bf16"})


def git_revision(path: str | os.PathLike[str] | None = None) -> str | None:
    """`git rev-parse HEAD` of the checkout holding `path` (default: this package), with a
    ``+dirty`` suffix when tracked files are modified; None outside a git checkout."""
    where = Path(path) if path is not None else Path(__file__).resolve().parent
    try:
        rev = subprocess.run(["git", "-C", str(where), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(where), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return rev + ("+dirty" if dirty else "") if rev else None
