"""Output directories written whole: checked first, filled in a temporary sibling, swapped in.

Commands that own their output directory (``codegen``, ``design``) replace it as a whole;
to never delete a user's files, an existing directory is replaced only when it is empty or
holds the command's own marker file (an earlier output of the same command).
"""

import shutil
import tempfile
from pathlib import Path

from .errors import ParameterError, received


def check_output_dir(out, marker: str) -> Path:
    """Resolve ``out`` and refuse what replacing it as a whole would destroy.

    Raises
    ------
    ParameterError
        ``out`` is the working directory or one of its parents, is a file, or is a
        non-empty directory without ``marker``.
    """
    path = Path(out).expanduser().resolve()
    cwd = Path.cwd().resolve()
    if path == cwd or path in cwd.parents:
        raise ParameterError(received("--out", str(out),
                                      "a directory of its own, not the working directory or "
                                      "a parent of it (it is replaced as a whole)"))
    if path.exists() and (not path.is_dir()
                          or (any(path.iterdir()) and not (path / marker).exists())):
        raise ParameterError(received(
            "--out", str(out), f"a new or empty directory, or an earlier output holding "
                               f"{marker} (it is replaced as a whole, and this one holds other "
                               "files)"))
    return path


def staging_dir(out: Path) -> Path:
    """A fresh temporary directory beside ``out`` (same file system: the swap is a rename)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}-", dir=out.parent))
    tmp.chmod(0o755)
    return tmp


def install_dir(tmp: Path, out: Path) -> None:
    """Swap the completed ``tmp`` in as ``out``; the previous ``out`` goes only after."""
    old = out.with_name(f".{out.name}.old")
    if old.exists():
        shutil.rmtree(old)
    if out.exists():
        out.rename(old)
    tmp.rename(out)
    if old.exists():
        shutil.rmtree(old)
