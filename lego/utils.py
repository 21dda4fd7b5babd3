"""Small shared helpers: seeding, device choice, the data folder, atomic writes."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import random
import re
import shutil
import tempfile
import typing
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Callable, Iterator, TypeVar

import numpy as np
import threadpoolctl
import torch

__all__ = [
    "T", "seed_everything", "warmup_cosine_lr", "step_generator", "apply_thread_setting", "resolve_device",
    "TrainingInterrupted", "deferred_interrupts", "frozen", "on_device", "default_device", "data_dir", "data_root",
    "clean_stale_temporaries", "check_writable", "check_number", "archive_problem", "atomic_path", "SHIPPED_NOTE", "check_new_output",
    "OUTPUT_MARKER", "check_output_dir", "atomic_dir", "read_format_file", "config_to_dict", "config_from_dict",
]

T = TypeVar("T")


def seed_everything(seed: int = 0) -> torch.Generator:
    """Seed Python, NumPy and torch (CPU and CUDA); return a seeded CPU generator."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    if torch.cuda.is_available():
        torch.cuda.manual_seed_all(seed)
    return torch.Generator().manual_seed(seed)


def warmup_cosine_lr(step: int, steps: int, warmup_steps: int, lr: float, lr_final: float) -> float:
    """Linear warm-up to ``lr`` over ``warmup_steps``, then cosine decay to ``lr_final`` at ``steps``."""
    if step < warmup_steps:
        return lr * (step + 1) / warmup_steps
    t = (step - warmup_steps) / max(1, steps - warmup_steps)
    return lr_final + 0.5 * (lr - lr_final) * (1 + math.cos(math.pi * min(t, 1.0)))


def step_generator(seed: int, step: int) -> torch.Generator:
    """A generator for one step: resuming at any step replays exactly the same draws."""
    return torch.Generator().manual_seed(seed * 1_000_003 + step)


def apply_thread_setting() -> int:
    """Set torch's intra-op threads and the BLAS pools numpy and scipy use (OpenBLAS, MKL, through
    threadpoolctl) from ``LEGO_THREADS`` (unset: what each picks); return torch's count.

    On a busy or shared 2-core machine, 2 threads can run slower than 1
    (measured: 10 fine-tuning steps 37 s with 2 threads against 16 s with 1
    while another job ran), so such machines should set ``LEGO_THREADS=1``. BLAS counts
    too: the eigen-solves and the landmark field's ridge fits are numpy's.
    """
    value = os.environ.get("LEGO_THREADS", "").strip()
    if value:
        if not value.isdigit() or int(value) < 1:
            raise ValueError(f"LEGO_THREADS must be a positive integer, got {value!r}")
        torch.set_num_threads(int(value))
        threadpoolctl.threadpool_limits(limits=int(value))  # process-wide, as torch's setting is
    return torch.get_num_threads()


def resolve_device(name: str) -> torch.device:
    """A torch device from a user's string, or ``ValueError`` saying why it cannot be used."""
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError) as exc:
        raise ValueError(f"unknown device {name!r}: use cpu, cuda or cuda:N") from exc
    if device.type == "cuda":
        if not torch.cuda.is_available():
            build = "a CPU-only torch build" if torch.version.cuda is None else "no visible NVIDIA GPU"
            raise ValueError(f"device {name!r} requested but CUDA is not available here ({build}); use --device cpu")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ValueError(f"device {name!r}: only {torch.cuda.device_count()} CUDA device(s) visible")
    elif device.type not in ("cpu", "mps"):
        raise ValueError(f"device {name!r} is not supported: use cpu, cuda or cuda:N")
    elif device.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(f"device {name!r} requested but MPS is not available here; use --device cpu")
    return device


class TrainingInterrupted(KeyboardInterrupt):
    """Training stopped by SIGINT/SIGTERM after saving its state (``checkpoint``, or None)."""

    def __init__(self, step: int, checkpoint: Path | None) -> None:
        super().__init__(f"interrupted after step {step}")
        self.step, self.checkpoint = step, checkpoint


@contextlib.contextmanager
def deferred_interrupts() -> Iterator[Callable[[], bool]]:
    """Turn the first SIGINT/SIGTERM into a flag that a training loop checks between steps.

    Yields ``stop_requested()``. A second signal interrupts at once. Outside the
    main thread (where handlers cannot be installed) the flag is never set.
    """
    import signal
    import threading

    requested = []
    if threading.current_thread() is not threading.main_thread():
        yield lambda: False
        return

    def handler(signum: int, frame: object) -> None:
        if requested:
            raise KeyboardInterrupt
        requested.append(signum)

    # A signal the caller ignores (a background job's SIGINT, nohup) stays ignored.
    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)
                if signal.getsignal(sig) is not signal.SIG_IGN}
    try:
        yield lambda: bool(requested)
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


@contextlib.contextmanager
def frozen(*modules: Any) -> Iterator[None]:
    """Freeze ``modules`` (eval mode, no gradients) inside the block; restore each parameter's
    ``requires_grad`` and each module's training mode afterwards, whatever happens inside.

    Non-modules (an encoder that is not an ``nn.Module``) are skipped.
    """
    mods = [m for m in modules if isinstance(m, torch.nn.Module)]
    saved = [([(p, p.requires_grad) for p in m.parameters()], [(sub, sub.training) for sub in m.modules()])
             for m in mods]
    try:
        for m in mods:
            m.eval()
            for p in m.parameters():
                p.requires_grad_(False)
        yield
    finally:
        for grads, modes in saved:
            for p, flag in grads:
                p.requires_grad_(flag)
            for sub, mode in modes:
                sub.training = mode


def on_device(module: Any, device: torch.device | str) -> Any:
    """``module`` itself when it is already on ``device``, else a copy moved there.

    ``nn.Module.to`` moves in place; a library function that needs a model on its
    network's device must not move the caller's model behind their back.
    """
    import copy
    import itertools

    device = torch.device(device)
    first = next(itertools.chain(module.buffers(), module.parameters()), None)
    if first is None or first.device == device or (device.index is None and first.device.type == device.type):
        return module
    return copy.deepcopy(module).to(device)


def default_device() -> torch.device:
    """CUDA when present, CPU otherwise."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def data_root() -> Path:
    """The shipped ``data`` folder, one subfolder per head (override with ``LEGO_DATA_ROOT``)."""
    env = os.environ.get("LEGO_DATA_ROOT")
    return Path(env) if env else Path(__file__).resolve().parent.parent / "data"


def data_dir() -> Path:
    """The tiny head's shipped ``data/synthetic`` folder (override with ``LEGO_DATA``)."""
    env = os.environ.get("LEGO_DATA")
    return Path(env) if env else data_root() / "synthetic"


# Temporary names carry the writer's PID, so a later run can tell a killed
# writer's leftovers (PID gone) from a concurrent writer's work in progress.
_TMP_TAG = ".lego-tmp-"


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def clean_stale_temporaries(folder: Path, name: str) -> list[Path]:
    """Delete the temporaries that killed writers of ``folder/name`` left behind.

    Only entries whose writer PID no longer runs (on this machine) are removed;
    returns what was removed.
    """
    removed = []
    if not folder.is_dir():
        return removed
    prefix = f".{name}{_TMP_TAG}"
    # A plain prefix test, not a glob: a name may hold [ ] * ?, which a pattern would read as wildcards.
    for entry in (e for e in folder.iterdir() if e.name.startswith(prefix)):
        pid = entry.name[len(prefix):].split("-", 1)[0]
        if not pid.isdigit() or _pid_alive(int(pid)):
            continue
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            entry.unlink(missing_ok=True)
        removed.append(entry)
    return removed


def check_writable(path: str | os.PathLike, *, what: str = "output", overwrite: bool = True) -> Path:
    """Check, before any work, that ``path`` can be written as a file; return it.

    Raises ``ValueError`` when a parent is a regular file, the folder is not
    writable, ``path`` is a folder, or (``overwrite=False``) it already exists.
    Creates nothing.
    """
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{what} {path} is a folder; give a file path")
    if (path.exists() or path.is_symlink()) and not overwrite:
        raise ValueError(f"{what} {path} already exists; pass --force to replace it or choose another path")
    parent = path.parent
    while not parent.exists():
        if parent == parent.parent:
            break
        parent = parent.parent
    if parent.exists() and not parent.is_dir():
        raise ValueError(f"cannot write {what} {path}: {parent} is a file, not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"cannot write {what} {path}: no write permission in {parent}")
    return path


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; move it into place only on success.

    The temporary file keeps ``path``'s suffix so that writers which dispatch on
    the extension (trimesh, PIL, numpy) still do the right thing. Leftovers of
    killed earlier writes to the same path are removed first.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    clean_stale_temporaries(path.parent, path.name)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}{_TMP_TAG}{os.getpid()}-", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.chmod(tmp_path, 0o666 & ~_umask())  # mkstemp makes 0600; data files are meant to be shared
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


SHIPPED_NOTE = "the notebooks' stored outputs were made with it, and a rerun on another CPU differs in the last bits"


def check_new_output(path: Path, *, force: bool, what: str, resume_hint: bool = False,
                      shipped_note: str = SHIPPED_NOTE) -> Path:
    """Refuse, before any work, an output that cannot be written or that exists without ``force``.

    The message names ``--force`` (and ``--resume`` with ``resume_hint``) and, for a
    file under the shipped ``data/synthetic``, why replacing it matters (``shipped_note``).
    """
    check_writable(path, what=what)
    if (path.exists() or path.is_symlink()) and not force:  # a dangling link is something there too
        shipped = data_dir().resolve() in path.resolve().parents
        why = f" It is a shipped file: {shipped_note}." if shipped else ""
        resume = " --resume to continue it," if resume_hint else ""
        raise ValueError(f"{what} {path} already exists and is left alone.{why} Pass --force to replace it,"
                         f"{resume} or --out PATH to write elsewhere")
    return path


# A folder that atomic_dir may replace carries this file (written by the
# command that made it), so a user's own folder is never taken for an output.
OUTPUT_MARKER = ".lego-output"


def check_output_dir(path: str | os.PathLike, *, owner: str, option: str = "--out") -> Path:
    """Check, before any work, that ``path`` may become (or be replaced by) ``owner``'s output folder.

    Allowed: a path that does not exist yet, an empty folder, or a folder an
    earlier ``owner`` run wrote (it holds :data:`OUTPUT_MARKER` naming ``owner``).
    Refused with ``ValueError``: a file, the working folder or one of its
    parents, and any other folder (its contents are the user's). ``option`` is the
    command-line option the messages name.
    """
    path = Path(path)
    resolved = path.resolve()
    if resolved == Path.cwd().resolve() or resolved in Path.cwd().resolve().parents or resolved == Path.home():
        raise ValueError(f"{option} {path} is the working folder, one of its parents or home; "
                         "give a new folder name such as demo_out")
    if path.exists() or path.is_symlink():
        if not path.is_dir() or path.is_symlink():
            raise ValueError(f"{option} {path} exists and is not a folder; it is left alone: choose another name")
        marker = path / OUTPUT_MARKER
        mine = marker.is_file() and marker.read_text(errors="replace").strip() == owner
        if not mine and any(path.iterdir()):
            raise ValueError(f"{option} {path} is a folder that {owner} did not write; its contents are left alone: "
                             "choose a new or empty folder")
    check_writable(path / OUTPUT_MARKER, what="output folder")
    return path


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike, *, owner: str = "lego") -> Iterator[Path]:
    """Yield a staging folder; it replaces ``path`` only if the block succeeds.

    A command that fails half-way leaves ``path`` as it was (absent or old).
    Only a folder that passes :func:`check_output_dir` is replaced (checked
    again at the commit); the staged folder is marked with ``owner``.
    Concurrent commits into one folder are serialized by a lock on the parent
    folder; stale staging folders of killed runs are removed.
    """
    import fcntl

    path = Path(path)
    check_output_dir(path, owner=owner)
    path.parent.mkdir(parents=True, exist_ok=True)
    clean_stale_temporaries(path.parent, path.name)
    stage = Path(tempfile.mkdtemp(prefix=f".{path.name}{_TMP_TAG}{os.getpid()}-", dir=path.parent))
    os.chmod(stage, 0o777 & ~_umask())  # mkdtemp makes 0700; outputs are meant to be shared
    try:
        yield stage
        (stage / OUTPUT_MARKER).write_text(owner + "\n")
        lock = os.open(path.parent, os.O_RDONLY)
        try:
            fcntl.flock(lock, fcntl.LOCK_EX)
            check_output_dir(path, owner=owner)  # it may have changed while we worked
            if path.exists():
                old = Path(tempfile.mkdtemp(prefix=f".{path.name}{_TMP_TAG}{os.getpid()}-old-", dir=path.parent))
                os.replace(path, old / path.name)
                os.replace(stage, path)
                shutil.rmtree(old)
            else:
                os.replace(stage, path)
        finally:
            os.close(lock)  # releases the lock
    finally:
        if stage.exists():
            shutil.rmtree(stage)


#: The members of a ``torch.save`` archive, below its one top-level folder.
_TORCH_MEMBER = re.compile(r"(data\.pkl|\.format_version|\.storage_alignment|byteorder|version|"
                           r"\.data/serialization_id|data/\d+)")


def archive_problem(path: Path, members: re.Pattern[str] | None = None) -> str | None:
    """Why a zip written by ``torch.save`` or ``np.savez`` should not be unpacked, or None: a compressed
    member (both writers store them; compression is how a small file unpacks to gigabytes), declared
    sizes larger than the file, or, with ``members``, a member whose name below the archive's one
    top-level folder the pattern does not match. Reads only the archive's directory."""
    try:
        with zipfile.ZipFile(path) as archive:
            infos = archive.infolist()
    except (zipfile.BadZipFile, OSError, ValueError) as exc:
        return f"a damaged archive: {exc}"
    prefixes = {m.filename.split("/", 1)[0] for m in infos}
    for m in infos:
        rest = m.filename.split("/", 1)[1] if "/" in m.filename else ""
        if members is not None and (len(prefixes) != 1 or not members.fullmatch(rest)):
            return f"its archive holds {m.filename!r}, which its writer never writes"
        if m.compress_type != zipfile.ZIP_STORED:
            return f"its member {m.filename!r} is compressed, which its writer never does (it could unpack to any size)"
    if sum(m.file_size for m in infos) > path.stat().st_size:
        return "its archive declares more bytes than the file holds"
    return None


def _check_torch_archive(path: Path, what: str) -> None:
    """Refuse, before torch unpacks anything, a zip that ``torch.save`` did not write (``archive_problem``)."""
    if not zipfile.is_zipfile(path):
        return  # not an archive: torch.load refuses it with its own reason
    problem = archive_problem(path, _TORCH_MEMBER)
    if problem:
        raise ValueError(f"{path} is not {what}: {problem}; refused before loading")


def read_format_file(path: str | os.PathLike, file_format: str, what: str) -> dict:
    """A ``torch.save``d dict read with ``weights_only=True`` (a file cannot run code),
    checked to carry ``"format": file_format``.

    Raises ``FileNotFoundError`` for a missing file and ``ValueError`` naming ``what`` the
    file should have been ("a lego checkpoint") for anything else torch or the format rejects.
    A file that pickles Python code (say a call to ``os.system``) is refused with a message
    saying so and naming the call.
    """
    import pickle  # local: only this function needs it

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist ({what} expected)")
    _check_torch_archive(path, what)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        # Weights-only loading refused something. torch's own message advises allow-listing
        # the global or weights_only=False, exactly what must not be done with an untrusted
        # file, so it is replaced (and not chained) by a plain one naming the pickled call.
        found = re.search(r"GLOBAL\s+([A-Za-z_][\w.]*)", re.sub(r"\x1b\[[0-9;]*m", "", str(exc)))
        if found:
            module, _, name = found.group(1).rpartition(".")
            module = {"": "builtins", "posix": "os", "nt": "os"}.get(module, module)  # os.system pickles as posix
            raise ValueError(f"{path} holds code (a pickled call to {module}.{name}) and was refused: it is not "
                             f"{what}, which holds only tensors and plain values") from None
        raise ValueError(f"{path} is not {what} (not a file of tensors and plain values that torch.save "
                         "writes)") from None
    except Exception as exc:  # torch raises many types for garbage; the user needs one message
        lines = re.sub(r"\x1b\[[0-9;]*m", "", str(exc)).strip().splitlines()
        reason = f"{type(exc).__name__}: {lines[0][:200]}" if lines else type(exc).__name__
        raise ValueError(f"{path} is not {what} (torch.load cannot read it: {reason})") from exc
    if not isinstance(payload, dict) or payload.get("format") != file_format:
        raise ValueError(f"{path} is not {what} (format {file_format!r} expected)")
    return payload


def config_to_dict(config: Any) -> dict[str, Any]:
    """A config dataclass as plain data, what a checkpoint stores: nested configs as dicts, tuples as lists
    (as JSON has them; :func:`config_from_dict` turns them back)."""
    def plain(value: Any) -> Any:
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        return [plain(v) for v in value] if isinstance(value, (list, tuple)) else value

    return plain(dataclasses.asdict(config))


def config_from_dict(cls: type[T], data: Mapping[str, Any]) -> T:
    """Rebuild a config dataclass from :func:`config_to_dict`'s output; nested config fields are rebuilt
    from their dicts, missing fields take their defaults, and an unknown field is a clear error."""
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ValueError(f"{cls.__name__} has no field {', '.join(map(repr, unknown))}")
    hints = typing.get_type_hints(cls)
    values = {}
    for name, value in data.items():
        kind = hints.get(name)
        if dataclasses.is_dataclass(kind) and isinstance(value, Mapping):
            value = config_from_dict(kind, value)
        elif isinstance(value, list) and typing.get_origin(kind) is tuple:
            value = tuple(value)
        values[name] = value
    return cls(**values)


def check_number(value: float, option: str, lo: float, hi: float, *, integer: bool = False) -> float:
    """``value`` if it is a finite number in ``[lo, hi]`` (an integer with ``integer``), else a ``ValueError``
    naming ``option`` and the range: every command checks its options with it before any work."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and lo <= value <= hi
    if ok and integer and not float(value).is_integer():
        ok = False
    if not ok:
        kind = "an integer" if integer else "a number"
        raise ValueError(f"{option} must be {kind} from {lo:g} to {hi:g}, got {value!r}")
    return value
