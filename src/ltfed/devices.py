"""Where tensors run, and in which precision: the `runtime` section of a run (`RuntimeConfig`):
`runtime.device = "auto" | "cpu" | "cuda" | "cuda:N"`, `runtime.precision = "fp32" | "bf16" | "auto"`, whether
the training step is compiled (`runtime.compile`) and how the process keeps its heap (`runtime.cpu_heap`). None
of them changes what is learned beyond rounding, so a resumed run may change any of them.

`auto` is the first CUDA device when torch sees one, else the CPU. Asking for CUDA where there is none
is one clear error. Frames and labels are built on the CPU and copied to the device from pinned memory
with non-blocking copies (`to_device`); results come back to the CPU for numpy.

Where each path runs: centralised training (CLL), evaluation and the frozen backbone's feature encoding
on `resolve_device(runtime.device)`; so do the simulator's engines (the silos' stacked parameters, their
optimiser state, the mixing and aggregation, the global model), and a Flower vehicle's local steps. A
torch.distributed rank trains on `rank_device`: cuda:LOCAL_RANK, one GPU per local rank. What is shared
or saved (checkpoints, federation and vehicle states, Flower messages) is copied to the CPU first, so
it loads anywhere; the consensus matrices stay float64 on the CPU and are cast where they are applied.

The CPU heap (`runtime.cpu_heap = "retain" | "system"`, `configure_cpu_heap`): glibc's malloc hands every block
above its mmap threshold (at most 32 MiB) back to the OS when it is freed and maps fresh, zero-filled pages for
the next. Training allocates and frees such blocks every step (the batched engine's stacked gradients and
activations: about 1 GB a step over 79 silos), and the page faults cost 45 % of a round there (docs/benchmarks.md
"Benchmarks"). "retain" (the default) lets blocks up to 1 GiB come from the process heap and keeps up to
1 GiB of freed memory for reuse; a training process's resident memory then stays near its high-water mark
instead of shrinking between steps. It is set once per process, on Linux with glibc (elsewhere, or under
another allocator such as a preloaded jemalloc, it changes nothing), and "system" leaves glibc's defaults (it
does not undo an earlier "retain" in the same process).

Compiled training steps (`runtime.compile = "off" | "on"`, `compiled`): "on" runs the step's forward pass and loss
through `torch.compile` (inductor: generated C++ on the CPU, Triton on CUDA), so its element-wise work (masks,
softmax, activations, normalisation) is fused into few kernels. It compiles at the first step (30-100 s on
2 CPU cores) and again where shapes change. Whether a compiler works is probed once per process and device type
with a one-line function: where it does not (no C++ compiler on the CPU), one warning says so and the step runs
eagerly. Compiled sums are ordered differently: a compiled run agrees with an eager one closely, not bit for bit.

Determinism: on the CPU a seed gives bit-identical runs on every path (the tests rely on it: the same
parameters whether `runtime.device` is cpu or auto on a machine without a GPU, and after a kill and
resume). On CUDA the same seed gives the same data, split, initialisation, batches, silo draws and
availability (all from numpy and CPU generators), but dropout draws from the CUDA generator (so a CUDA
run's dropout masks are not the CPU run's), and some kernels (cuDNN convolutions, atomic adds, vmap's
batched matmuls) reorder floating-point sums: a CUDA run agrees closely with the CPU run, not bit for bit,
and two CUDA runs agree bit for bit only with `torch.use_deterministic_algorithms(True)` (and
CUBLAS_WORKSPACE_CONFIG=:4096:8) at a speed cost. The federation states save the CUDA generator too, so
a resumed CUDA run continues the same dropout stream.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import os
import platform
import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, TypeVar

import torch
from torch import Tensor, nn

from ltfed.checks import check_choice
from ltfed.errors import ConfigError

DEVICE_SYNTAX = re.compile(r"auto|cpu|cuda(:\d+)?")
CPU_HEAPS = ("retain", "system")
TORCH_PRECISIONS = ("fp32", "bf16")
PRECISIONS = (*TORCH_PRECISIONS, "auto")
COMPILE_MODES = ("off", "on")


@dataclass(frozen=True)
class RuntimeConfig:
    """Where and how a run computes, never what it learns (the recipe is `train`): every scenario trains,
    evaluates and encodes features by it. A resumed run may change any key: numbers agree to rounding."""

    # auto (CUDA when torch sees one) | cpu | cuda | cuda:N: where every scenario trains, evaluates and encodes
    # features (a torchrun rank: cuda:LOCAL_RANK, `rank_device`); flip it to train on a GPU, or to keep a GPU free
    device: str = "auto"
    # fp32 | bf16 (torch.autocast: matrix products and convolutions in bfloat16, optimiser state and loss in fp32)
    # | auto (bf16 where the device has fast bf16: `has_fast_bf16`): flip it for speed on a GPU or an AMX CPU
    precision: str = "fp32"
    # off | on (`compiled`): each training step's forward pass and loss through torch.compile, in every scenario
    # (CLL's step, the loop engine's, the batched engine's vmapped per-silo gradients); compiling takes tens of
    # seconds on a CPU for a modest gain per step, so it pays off only for long runs; where no compiler works,
    # one warning and eager steps
    compile: str = "off"
    # retain | system (`configure_cpu_heap`): "retain" keeps the large blocks training frees every step in the
    # process heap for reuse instead of glibc unmapping them and faulting fresh pages in; "system" (glibc's
    # defaults) gives the memory back between steps, for a machine shared with other jobs. Linux/glibc only
    cpu_heap: str = "retain"

    def __post_init__(self) -> None:
        check_device_name("runtime.device", self.device)
        check_choice("runtime.precision", self.precision, PRECISIONS)
        check_choice("runtime.cpu_heap", self.cpu_heap, CPU_HEAPS)
        check_choice("runtime.compile", self.compile, COMPILE_MODES)


# the runtime's keys were the train section's: a run config's MOVED_KEYS (`ltfed.config.upgrade_stored`)
MOVED_FROM_TRAIN = {f"train.{key}": f"runtime.{key}" for key in ("device", "precision", "compile", "cpu_heap")}


def check_device_name(field: str, value: str) -> None:
    """ConfigError unless `value` is auto, cpu, cuda or cuda:N (whether that device exists is checked
    when it is used: `resolve_device`)."""
    if not isinstance(value, str) or not DEVICE_SYNTAX.fullmatch(value):
        raise ConfigError(f"{field}: {value!r} is not a device; use auto, cpu, cuda or cuda:N")


def resolve_device(value: str, field: str = "runtime.device") -> torch.device:
    """The torch device `value` names; ConfigError (one line) for CUDA on a machine without it."""
    check_device_name(field, value)
    if value == "auto":
        return torch.device("cuda", 0) if torch.cuda.is_available() else torch.device("cpu")
    if value == "cpu":
        return torch.device("cpu")
    if not torch.cuda.is_available():
        build = f"CUDA {torch.version.cuda}" if torch.version.cuda else "a CPU-only build"
        raise ConfigError(f"{field} = {value}: torch {torch.__version__} ({build}) sees no CUDA device here; "
                          f"use {field}=cpu (or auto, which picks CUDA where there is one)")
    device = torch.device(value if ":" in value else "cuda:0")
    if device.index >= torch.cuda.device_count():
        raise ConfigError(f"{field} = {value}: this machine has {torch.cuda.device_count()} CUDA device(s) "
                          f"(cuda:0 to cuda:{torch.cuda.device_count() - 1})")
    return device


def rank_device(value: str, local_rank: int, local_world_size: int, field: str = "runtime.device") -> torch.device:
    """The device a torch.distributed rank trains on: one GPU per local rank, cuda:LOCAL_RANK.

    cpu: the CPU; auto: cuda:LOCAL_RANK when this machine has a GPU for every one of its
    `local_world_size` ranks, else the CPU (every rank of the machine decides alike); cuda: cuda:LOCAL_RANK,
    ConfigError (one line) when this rank's LOCAL_RANK has no GPU, and on its siblings too (a machine
    with fewer GPUs than ranks stops all of them at once, not one and a timeout); cuda:N is refused (each
    rank's GPU is its LOCAL_RANK's)."""
    check_device_name(field, value)
    gpus = torch.cuda.device_count() if torch.cuda.is_available() else 0
    if value == "cpu" or (value == "auto" and (gpus == 0 or local_world_size > gpus or local_rank >= gpus)):
        return torch.device("cpu")
    if value not in ("auto", "cuda"):
        raise ConfigError(f"{field} = {value}: on torch.distributed each rank trains on its own GPU, "
                          f"cuda:LOCAL_RANK; set {field} = cuda (or auto)")
    resolve_device(value, field)  # no CUDA at all: the usual line
    if local_rank >= gpus or local_world_size > gpus:
        without = f"{gpus}" if local_world_size - 1 == gpus else f"{gpus} to {local_world_size - 1}"
        whose = (f"this rank's LOCAL_RANK = {local_rank} has no GPU of its own" if local_rank >= gpus else
                 f"LOCAL_RANK {without} of this machine's {local_world_size} ranks have no GPU")
        raise ConfigError(f"{field} = {value}: {whose} (this machine has {gpus}: cuda:0 to cuda:{gpus - 1}; one GPU "
                          f"per local rank); start at most {gpus} rank(s) per machine (torchrun --nproc-per-node "
                          f"{gpus}) or set {field} = cpu")
    return torch.device("cuda", local_rank)


def local_ranks() -> tuple[int, int]:
    """(LOCAL_RANK, LOCAL_WORLD_SIZE) of this process as torchrun sets them ((0, 1) when not launched so)."""
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    return local_rank, int(os.environ.get("LOCAL_WORLD_SIZE", str(local_rank + 1)))


def training_device(value: str, distributed: bool, field: str = "runtime.device") -> torch.device:
    """Where this process trains: `resolve_device(value)`, or as a torch.distributed rank `rank_device` at
    this process's LOCAL_RANK and LOCAL_WORLD_SIZE. ConfigError (one line) for a GPU this machine lacks."""
    return rank_device(value, *local_ranks(), field) if distributed else resolve_device(value, field)


def model_device(model: nn.Module) -> torch.device:
    """The device of `model`'s parameters (the CPU for a model without any)."""
    parameter = next(model.parameters(), None)
    return parameter.device if parameter is not None else torch.device("cpu")


def to_device(tensor: Tensor | None, device: torch.device) -> Tensor | None:
    """`tensor` on `device`: unchanged on the CPU; else copied from pinned memory without blocking."""
    if tensor is None or tensor.device == device:
        return tensor
    if device.type == "cuda" and tensor.device.type == "cpu":
        return tensor.pin_memory().to(device, non_blocking=True)
    return tensor.to(device)


def has_fast_bf16(device: torch.device) -> bool:
    """Whether bfloat16 matrix products run faster than float32 on `device`: a CUDA device that supports
    bf16, or a CPU with AMX tiles (Linux's `amx_bf16` flag). AVX-512 CPUs without AMX emulate bf16 products
    more slowly than fp32 (measured on 2 CPU cores: 19 against 63 GFLOP/s for 2048² matmuls)."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "amx_bf16" in flags.split()


def resolve_precision(value: str, device: torch.device, field: str = "runtime.precision") -> str:
    """fp32 or bf16: `value`, with auto picking bf16 where the device has fast bf16 (`has_fast_bf16`)."""
    if value not in PRECISIONS:
        raise ConfigError(f"{field}: {value!r} is not a precision; use one of {list(PRECISIONS)}")
    if value == "auto":
        return "bf16" if has_fast_bf16(device) else "fp32"
    return value


def autocast(precision: str, device: torch.device | str = "cpu"):
    """A context running torch in `precision`: "fp32" (nothing changes) or "bf16" (torch.autocast: matrix
    products and convolutions in bfloat16, fast on CPUs with AMX and on recent GPUs; the rest stays fp32)."""
    if precision not in TORCH_PRECISIONS:
        raise ConfigError(f"--precision: the torch backend runs {list(TORCH_PRECISIONS)}, got {precision!r}")
    device_type = torch.device(device).type
    return contextlib.nullcontext() if precision == "fp32" else torch.autocast(device_type, dtype=torch.bfloat16)


# mallopt's parameters (glibc's <malloc.h>) and the sizes "retain" sets them to
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
RETAINED_BLOCK_BYTES = 1 << 30
_heap_retained = False


def configure_cpu_heap(mode: str, field: str = "runtime.cpu_heap") -> bool:
    """Apply `runtime.cpu_heap` to this process (module docstring): "retain" raises glibc's mmap and trim
    thresholds to `RETAINED_BLOCK_BYTES`, so the large blocks training frees every step are reused rather than
    unmapped and faulted in again; "system" changes nothing. True when this call (or an earlier one) retained
    the heap; False for "system" and where glibc's mallopt is not there (not Linux/glibc)."""
    global _heap_retained
    if mode not in CPU_HEAPS:
        raise ConfigError(f"{field}: {mode!r} is not a CPU heap mode; use one of {list(CPU_HEAPS)}")
    if mode == "system" or _heap_retained:
        return _heap_retained
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    # mallopt returns 1 on success; the mmap threshold is the one that matters (the trim threshold only
    # keeps the heap's freed top for the next step)
    _heap_retained = bool(mallopt(_M_MMAP_THRESHOLD, RETAINED_BLOCK_BYTES))
    mallopt(_M_TRIM_THRESHOLD, RETAINED_BLOCK_BYTES)
    return _heap_retained


StepFn = TypeVar("StepFn", bound=Callable)


def compiled(fn: StepFn, mode: str, device: torch.device | str, what: str, field: str = "runtime.compile") -> StepFn:
    """`fn` through `torch.compile` when `mode` is "on" and a compiler works on `device` (`compiler_works`), else
    `fn` itself (module docstring); `what` names the step in the warning when the compiler does not work."""
    check_choice(field, mode, COMPILE_MODES)
    if mode == "off":
        return fn
    reason = compiler_works(torch.device(device).type)
    if reason is not None:
        warnings.warn(f"{field}: torch.compile does not work here ({reason}); {what} runs eagerly",
                      RuntimeWarning, stacklevel=2)
        return fn
    return torch.compile(fn)


@functools.lru_cache(maxsize=None)
def compiler_works(device_type: str) -> str | None:
    """None when torch.compile compiles and runs a one-line function on `device_type` in this process; else
    why not, in one line (e.g. no working C++ compiler). Probed once per process and device type."""
    try:
        probe = torch.compile(lambda x: x * 2 + 1, dynamic=False)
        ok = bool((probe(torch.zeros(2, device=device_type)) == 1).all())
    except Exception as error:  # any failure to compile means: run eagerly (the reason is warned)
        while getattr(error, "inner_exception", None) is not None:  # the backend's own error, not dynamo's wrapper
            error = error.inner_exception
        lines = str(error).strip().splitlines()
        return f"{type(error).__name__}: {lines[0] if lines else ''}"
    return None if ok else "the probe computed a wrong value"
