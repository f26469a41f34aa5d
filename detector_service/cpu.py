"""What this CPU does natively, and the arithmetic the detector runs in because of it.

Why one module: training (``train --precision``, ``train-crops --precision``) and
inference (``Detector(precision=)``) all ask whether bfloat16 is native here, and a
wrong answer is not a little slower but several times slower, so the question has one
answer in one place.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Literal, get_args

from shared_schemas.detector import Precision

BF16_CPU_FLAGS = ("avx512_bf16", "amx_bf16")
"""The x86 features that run bfloat16 convolutions natively (``/proc/cpuinfo`` names)."""

RequestedPrecision = Literal["auto", "fp32", "bf16"]
"""What a caller asks for, to train or to serve: ``auto`` is bfloat16 where it is native,
else float32."""


def native_bf16(cpuinfo: Path = Path("/proc/cpuinfo")) -> bool | None:
    """Whether this CPU runs bfloat16 natively; None where its flags cannot be read.

    Why ask: without it oneDNN emulates bfloat16, and bfloat16 is not a little slower
    but several times slower (training the shipped recipe's model on an AVX2-only AMD
    EPYC: 28 against 244 images/s in float32), where the dev machine's AVX-512 BF16
    makes training ~1.5x and inference 1.3-1.7x faster.
    """
    try:
        text = cpuinfo.read_text()
    except OSError:
        return None
    flags = {
        flag for line in text.splitlines() if line.startswith("flags") for flag in line.split()
    }
    if not flags:
        return None
    return any(flag in flags for flag in BF16_CPU_FLAGS)


def resolve_precision(
    requested: RequestedPrecision, cpuinfo: Path = Path("/proc/cpuinfo")
) -> Precision:
    """``auto`` made definite: bfloat16 only where the CPU says it is native."""
    if requested != "auto":
        return requested
    return "bf16" if native_bf16(cpuinfo) else "fp32"


def training_precision(
    requested: RequestedPrecision, command: str, cpuinfo: Path = Path("/proc/cpuinfo")
) -> Precision:
    """The arithmetic a training run's forward pass takes (``resolve_precision``), said on
    stderr when it is bfloat16 asked for by name on a CPU that would emulate it: there
    the run takes several times float32's time (``native_bf16``), and ``auto`` would
    not have."""
    if requested == "bf16" and native_bf16(cpuinfo) is False:
        print(
            f"{command}: this CPU has no native bfloat16 ({' or '.join(BF16_CPU_FLAGS)}): "
            "--precision bf16 is emulated and runs several times slower than fp32 "
            "(--precision auto takes fp32 here)",
            file=sys.stderr,
            flush=True,
        )
    return resolve_precision(requested, cpuinfo)


def add_training_precision_option(
    parser: argparse.ArgumentParser, default: RequestedPrecision
) -> None:
    """``--precision`` of both trainers (``train``, ``train-crops``): one option, read by
    ``training_precision``."""
    parser.add_argument(
        "--precision",
        choices=get_args(RequestedPrecision),
        default=default,
        help="the forward pass in float32 or under bfloat16 autocast; auto: bf16 where the "
        "CPU has it natively, else fp32",
    )
