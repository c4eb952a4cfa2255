"""Files in and out: atomic writes, safe reading of .npz and TOML inputs, run folders, provenance (version, commit)."""

from __future__ import annotations

import os
import subprocess
import tempfile

__all__ = ["atomic_write", "check_run_folder", "package_version", "read_npz", "read_toml", "save_figure",
           "source_commit"]


def atomic_write(path: str, write) -> None:
    """Write ``path`` through ``write(binary file)`` to a temporary name in its folder, then rename it.

    A kill leaves either the old file or the new one, never half of one.
    """
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=os.path.splitext(path)[1])
    mask = os.umask(0)
    os.umask(mask)
    os.fchmod(fd, 0o666 & ~mask)  # as open() would make it (mkstemp makes it owner-only)
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def source_commit() -> str:
    """``git describe --always --dirty`` of the package's source tree (``"unknown"`` outside a checkout)."""
    here = os.path.dirname(os.path.abspath(__file__))
    try:
        out = subprocess.run(["git", "-C", here, "describe", "--always", "--dirty"], capture_output=True, text=True,
                             timeout=10)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def package_version() -> str:
    """The installed jaxmpc version (``"unknown"`` when not installed)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("jaxmpc")
    except PackageNotFoundError:
        return "unknown"


def read_toml(path: str, what: str) -> dict:
    """Parse the TOML file ``path``; a ``ValueError`` naming it (as ``what``) if it cannot be read or parsed."""
    import tomllib

    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except OSError as err:
        raise ValueError(f"cannot read {what} {path!r}: {err.strerror or err}") from None
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{what} {path!r} is not valid TOML: {err}") from None


def check_run_folder(out: str, config, name: str, load, *, resume: bool) -> bool:
    """A run's output folder: for a resume, ``out/name`` must hold ``config``; else ``out`` must be new or empty.

    Returns ``True`` when ``out`` is new (the caller creates it and writes ``name``).
    """
    path = os.path.join(out, name)
    if resume:
        if not os.path.isfile(path):
            raise ValueError(f"--resume {out}: not a run folder of this kind (no {name})")
        if load(path) != config:
            raise ValueError(f"--resume {out}: its {name} differs from the configuration given")
        return False
    try:
        if os.path.exists(out) and (not os.path.isdir(out) or os.listdir(out)):
            raise ValueError(f"--out {out}: exists and is not an empty folder (use --resume {out} to continue it)")
        os.makedirs(out, exist_ok=True)
    except OSError as err:
        raise ValueError(f"--out {out}: cannot use it ({err.strerror or err})") from None
    return True


def save_figure(fig, path, dpi: float) -> None:
    """``fig.savefig`` through :func:`atomic_write` (format from the extension): a kill never leaves half an image."""
    path = os.fspath(path)
    fmt = os.path.splitext(path)[1].lstrip(".").lower() or "png"
    atomic_write(path, lambda fh: fig.savefig(fh, format=fmt, dpi=dpi))


def read_npz(path: str, what: str) -> dict:
    """The arrays of the ``.npz`` archive ``path`` (``what`` names it), or a ``ValueError`` saying what is wrong.

    Never unpickles: object arrays are refused, naming the key.
    """
    import zipfile
    import zlib

    import numpy as np

    what = f"{what} {path!r}"
    try:
        with open(path, "rb") as fh:
            magic = fh.read(6)
    except OSError as err:
        raise ValueError(f"cannot read {what}: {err.strerror or err}") from None
    if not magic:
        raise ValueError(f"{what} is empty")
    if magic.startswith(b"\x93NUMPY"):
        raise ValueError(f"{what} is a single .npy array, not an .npz archive of named arrays")
    if not magic.startswith(b"PK"):
        raise ValueError(f"{what} is not an .npz archive (a zip file of .npy arrays)")
    with open(path, "rb") as fh:  # our handle: closed even when numpy fails half way through the archive
        try:
            data = np.load(fh, allow_pickle=False)
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
            raise ValueError(f"{what} is damaged or truncated: not a readable .npz archive ({err})") from None
        arrays = {}
        with data:
            for key in data.files:
                try:
                    arrays[key] = data[key]
                except ValueError as err:
                    if "allow_pickle" in str(err) or "Object arrays" in str(err):
                        raise ValueError(f"{what}: key {key!r} holds Python objects; jaxmpc reads only numbers, "
                                         "booleans and strings") from None
                    raise ValueError(f"{what}: key {key!r} cannot be read ({err})") from None
                except (OSError, EOFError, zipfile.BadZipFile, zlib.error, NotImplementedError) as err:
                    raise ValueError(f"{what} is damaged: key {key!r} cannot be read ({err})") from None
    return arrays
