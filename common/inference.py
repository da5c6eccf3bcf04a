"""Run a torch ``nn.Module`` through eager torch, ONNX Runtime or OpenVINO with one numpy-in/numpy-out call.

Training stays in PyTorch; inference may not need it. :func:`compile_net` takes the module a service
built from its committed weights and returns a :class:`Net`: ``net(*arrays) -> tuple of arrays``, the
same call whichever runtime runs it. The runtimes (:data:`RUNTIMES`):

* ``torch``: the module itself, eager, under ``torch.inference_mode`` (torch's thread count is
  process-wide and stays the entry point's to set);
* ``onnx``: ONNX Runtime's CPU provider on the module exported to ONNX;
* ``openvino``: OpenVINO's CPU plugin on the same ONNX graph, in f32 (set explicitly: on a CPU with
  AMX, OpenVINO would otherwise pick bf16 by itself);
* ``openvino-bf16``: the same in bf16 (AMX hosts; elsewhere OpenVINO emulates it, slowly).

The export is ``torch.onnx.export`` (the torch.export-based exporter, with onnxscript) of the module
the service will run, at service start-up. It takes seconds, so its ONNX file is kept in an
:class:`ExportCache` folder under a key made of the weight file's sha256 and everything else the graph
depends on; nothing exported is committed. Each non-torch runtime is checked against torch on one
example input at start-up. When a runtime package is missing, the export fails, or the check fails, the
net runs in torch and one warning says why (:attr:`Net.runtime` is what actually runs).
"""

from __future__ import annotations

import hashlib
import importlib
import logging
import os
import tempfile
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any, Protocol

import numpy as np

from common.settings import SettingsError

RUNTIMES = ("torch", "onnx", "openvino", "openvino-bf16")
PACKAGES = MappingProxyType({"onnx": "onnxruntime", "openvino": "openvino", "openvino-bf16": "openvino"})
# The defaults, by measurement (bench/runtime_sweep.py, docs/performance.md): the fastest runtime per network
# that keeps torch's accuracy within the parity bounds on a 2-core AVX2 host. Other CPUs may favour another
# runtime, so rerun the sweep on yours. Both f32; bf16 is an option for AMX hosts, not a default.
DETECTOR_RUNTIME = "onnx"
INPAINTER_RUNTIME = "onnx"
OPSET = 18                      # the torch.export-based exporter's lowest native opset
CACHE_ENV = "KEYSERVO_CACHE"    # folder of exported files; default $XDG_CACHE_HOME/keyservo, ~/.cache/keyservo
LOG = logging.getLogger("keyservo.inference")
EXPORTER_LOGGERS = ("torch.onnx", "torch.export", "torch._dynamo", "torch.fx", "onnxscript", "onnx_ir")


def check_runtime(runtime: str, flag: str = "--runtime") -> str:
    """``runtime`` when it is one of :data:`RUNTIMES`; a one-line ValueError naming the choices otherwise."""
    if runtime not in RUNTIMES:
        raise SettingsError(f"{flag} {runtime!r}: choose one of {', '.join(RUNTIMES)}")
    return runtime


def file_sha256(path: str | os.PathLike[str]) -> str:
    """The hex sha256 of a file's bytes (the export cache's key for a weights file)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


AUTO_THREADS = 0   # ``--threads 0``: :func:`network_threads` picks
MAX_AUTO_THREADS = 2
THREADS_HELP = "the network's and its resize's threads; 0: two for onnx/openvino (one on one core), one for torch"
CHAIN_THREADS_HELP = "detect's and inpaint's network threads (--threads on each); 0: their default"


def check_threads(threads: int, flag: str = "--threads") -> int:
    """``threads`` when it is a count or :data:`AUTO_THREADS`; a one-line ValueError otherwise."""
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 0:
        raise SettingsError(f"{flag} {threads!r}: use a positive count, or 0 for the default")
    return threads


def network_threads(threads: int, runtime: str) -> int:
    """A network's threads for ``--threads``: a positive count as given; :data:`AUTO_THREADS` (the default):
    min(2, CPUs) for an inference runtime, 1 for eager torch.

    Two threads for ONNX Runtime and OpenVINO: the chain's stages work one after another on a frame, so a
    stage's second thread finds the second core free, and a parallel loop of either runtime hands its blocks
    out on demand, so a busy second core costs the loop its share, not a barrier wait. Torch's OpenMP waits at
    its barriers for whole scheduler slices while another process holds the second core, so torch keeps one
    thread unless told otherwise.
    """
    if check_threads(threads) != AUTO_THREADS:
        return threads
    return 1 if runtime == "torch" else max(1, min(MAX_AUTO_THREADS, os.cpu_count() or 1))


def set_process_threads(n: int) -> None:
    """Set torch's process-wide thread pool to ``n`` threads and OpenCV's to one (a service's start-up, once).

    OpenCV's pool (its resizes and blurs) defaults to every core, and a second thread costs more than it
    gains on a shared 2-core host (bench/stage_breakdown.py measures it). The resizes that feed the networks
    run their own bands in parallel instead (:class:`common.views.AreaResize`).
    """
    import cv2
    import torch

    torch.set_num_threads(n)
    cv2.setNumThreads(1)


def process_threads() -> str:
    """The process's thread pools as a service logs them: ``"torch N, OpenCV M"``."""
    import cv2
    import torch

    return f"torch {torch.get_num_threads()}, OpenCV {cv2.getNumThreads()}"


class Net(Protocol):
    """``net(*inputs) -> outputs``: numpy arrays in, a tuple of numpy arrays out; ``runtime`` names what runs."""

    runtime: str

    def __call__(self, *inputs: np.ndarray) -> tuple[np.ndarray, ...]: ...


# --------------------------------------------------------------------------------------------- export


def export_onnx(module: Any, example: Sequence[np.ndarray]) -> bytes:
    """The ONNX bytes of ``module`` (eval mode) for inputs shaped and typed as ``example`` (static shapes)."""
    import torch

    args = tuple(torch.from_numpy(np.ascontiguousarray(a)) for a in example)
    with warnings.catch_warnings(), _quiet(EXPORTER_LOGGERS):
        warnings.simplefilter("ignore")
        program = torch.onnx.export(module.eval(), args, dynamo=True, opset_version=OPSET, verbose=False,
                                    optimize=True)
    return program.model_proto.SerializeToString()


@contextmanager
def _quiet(names: Sequence[str]) -> Iterator[None]:
    """Raise the given loggers to ERROR for the block (the exporter's notes on skipped ops and opsets)."""
    levels = [(lg, lg.level) for lg in map(logging.getLogger, names)]
    for lg, _ in levels:
        lg.setLevel(logging.ERROR)
    try:
        yield
    finally:
        for lg, level in levels:
            lg.setLevel(level)


def _default_cache_dir() -> Path:
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "keyservo"


class ExportCache:
    """Exported ONNX files in one folder, named by a key: ``<weights sha256>-<hash of the graph's recipe>.onnx``.

    The recipe is the caller's ``tag`` (what wraps the network: pre/post-processing, fusion), the input
    shapes and dtypes, the torch version and the opset: a change to any of them exports afresh. Files are
    written atomically (a concurrent start-up of the same service reads a whole file or exports itself).
    A folder that cannot be written only costs the export at each start-up.
    """

    def __init__(self, folder: str | os.PathLike[str] | None = None) -> None:
        self.folder = Path(folder) if folder else _default_cache_dir() / "onnx"

    def key(self, weights_sha256: str, tag: str, example: Sequence[np.ndarray]) -> str:
        import torch

        recipe = "|".join([tag, *(f"{a.dtype}{list(a.shape)}" for a in example), torch.__version__, str(OPSET)])
        return f"{weights_sha256}-{hashlib.sha256(recipe.encode()).hexdigest()[:16]}"

    def onnx(self, module: Any, example: Sequence[np.ndarray], weights_sha256: str, tag: str) -> bytes:
        """The cached ONNX bytes for this key, exporting (and storing) them on a miss."""
        path = self.folder / f"{self.key(weights_sha256, tag, example)}.onnx"
        if path.is_file():
            return path.read_bytes()
        data = export_onnx(module, example)
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=self.folder, suffix=".part")
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            os.chmod(tmp, 0o644)              # mkstemp makes it private; it holds nothing the weights do not
            os.replace(tmp, path)
        except OSError as exc:
            LOG.info("could not keep the exported graph in %s (%s); it is exported at each start", self.folder, exc)
        return data


# --------------------------------------------------------------------------------------------- runtimes


class TorchNet:
    """The module itself, eager, under ``torch.inference_mode``; torch's thread count is left as it is."""

    runtime = "torch"

    def __init__(self, module: Any) -> None:
        self.module = module.eval()

    def __call__(self, *inputs: np.ndarray) -> tuple[np.ndarray, ...]:
        import torch

        with torch.inference_mode():
            out = self.module(*(torch.from_numpy(a) for a in inputs))
        return tuple(o.numpy() for o in (out if isinstance(out, (tuple, list)) else (out,)))


class OnnxRuntimeNet:
    """ONNX Runtime, CPU provider, ``threads`` intra-op threads, sequential execution, no spinning threads."""

    runtime = "onnx"

    def __init__(self, onnx_bytes: bytes, threads: int) -> None:
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.log_severity_level = 3
        # spinning workers would hold a core another process needs (the services share 2 cores)
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self.session = ort.InferenceSession(onnx_bytes, opts, providers=["CPUExecutionProvider"])
        self._names = [i.name for i in self.session.get_inputs()]

    def __call__(self, *inputs: np.ndarray) -> tuple[np.ndarray, ...]:
        return tuple(self.session.run(None, dict(zip(self._names, inputs, strict=True))))


class OpenVinoNet:
    """OpenVINO's CPU plugin: latency hint, one stream, ``threads`` threads, no core pinning, f32 or bf16."""

    def __init__(self, onnx_bytes: bytes, threads: int, precision: str = "f32") -> None:
        import io

        import openvino as ov

        self.runtime = "openvino" if precision == "f32" else f"openvino-{precision}"
        model = ov.convert_model(io.BytesIO(onnx_bytes))
        self.compiled = ov.Core().compile_model(model, "CPU", {
            "INFERENCE_NUM_THREADS": threads, "NUM_STREAMS": 1, "PERFORMANCE_HINT": "LATENCY",
            "INFERENCE_PRECISION_HINT": precision, "ENABLE_CPU_PINNING": False})
        self._request = self.compiled.create_infer_request()
        self._n_out = len(self.compiled.outputs)

    def __call__(self, *inputs: np.ndarray) -> tuple[np.ndarray, ...]:
        self._request.infer(list(inputs), share_inputs=True)
        return tuple(self._request.get_output_tensor(i).data.copy() for i in range(self._n_out))


def _build(runtime: str, onnx_bytes: bytes, threads: int) -> Net:
    if runtime == "onnx":
        return OnnxRuntimeNet(onnx_bytes, threads)
    return OpenVinoNet(onnx_bytes, threads, "bf16" if runtime == "openvino-bf16" else "f32")


@dataclass(frozen=True)
class Tolerance:
    """How far a runtime's outputs may be from torch's on the start-up check, ``max|a − b|`` over every output:
    ``f32`` for the f32 runtimes, ``bf16`` for bf16 (8 mantissa bits). The check catches a broken export or
    runtime, not a precision loss: the accuracy itself is measured on real frames (bench/runtime_sweep.py)."""

    f32: float
    bf16: float

    def of(self, runtime: str) -> float:
        return self.bf16 if runtime.endswith("-bf16") else self.f32


def max_abs_diff(a: Sequence[np.ndarray], b: Sequence[np.ndarray]) -> float:
    """The largest element-wise |a − b| over paired outputs (inf when their shapes differ)."""
    if len(a) != len(b) or any(x.shape != y.shape for x, y in zip(a, b, strict=True)):
        return float("inf")
    return max(float(np.max(np.abs(x.astype(np.float64) - y))) for x, y in zip(a, b, strict=True))


def compile_net(module: Any, example: Sequence[np.ndarray], runtime: str, *, threads: int = 1,
                weights_sha256: str = "", tag: str = "", cache: ExportCache | None = None,
                tolerance: Tolerance | None = None, log: logging.Logger = LOG, what: str = "network") -> Net:
    """``module`` (eval mode, from the weights whose sha256 is ``weights_sha256``) to run with ``runtime``.

    ``example``: inputs of the shapes and dtypes every call will use (the export has static shapes); the
    start-up check runs them through torch and the runtime and, when ``tolerance`` is given, falls back to
    torch if an output is further off. ``tag`` names what the module computes (part of the cache key);
    without ``weights_sha256`` nothing is cached. Any fallback logs one warning on ``log`` naming ``what``.
    """
    check_runtime(runtime)
    torch_net = TorchNet(module)
    if runtime == "torch":
        return torch_net
    try:
        importlib.import_module(PACKAGES[runtime])
    except ImportError as exc:
        log.warning("%s: runtime %s needs the %s package (%s); running it in torch", what, runtime,
                    PACKAGES[runtime], exc)
        return torch_net
    try:
        if weights_sha256:
            data = (cache or ExportCache()).onnx(module, example, weights_sha256, tag)
        else:
            data = export_onnx(module, example)
        net = _build(runtime, data, threads)
        got = net(*example)
    except Exception as exc:  # the exporter and both runtimes raise many types; any of them means "use torch"
        log.warning("%s: runtime %s failed to start (%s: %s); running it in torch", what, runtime,
                    type(exc).__name__, str(exc).splitlines()[0][:200] if str(exc) else "")
        return torch_net
    if tolerance is not None:
        diff, allowed = max_abs_diff(got, torch_net(*example)), tolerance.of(runtime)
        if not diff <= allowed:
            log.warning("%s: runtime %s is %.3g off torch on the start-up check (allowed %.3g); running it in "
                        "torch", what, runtime, diff, allowed)
            return torch_net
    return net
