"""The output folder of ``deepfuse synth``: what a generator writes there, whether a folder
already holds another generated dataset, and clearing exactly what the generators write.

A rerun with the same request (same subjects, sequences, frames, seed, format, ...) replaces
every file with an identical one, so it is allowed; a folder holding another dataset (another
request, or the generators' files without a record of the request) would end up mixing old and
new sequences (stale trials, a camera with both a video and a PNG folder), so the generators
refuse it unless told to overwrite, which deletes only what they write. A folder with such
entries but no record of a generator (a real dataset, say) is always refused: nothing in it is
deleted or overwritten.

A generator writes its record twice: first (:func:`record_start`) with the request alone, before
any data, then complete at the end. A generation that fails half way (out of memory, interrupted)
so leaves a folder that a rerun of the same request completes and ``overwrite`` clears, instead of
data without a record, which every later run would refuse as a possible real dataset.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path
from typing import Any

from .._validate import as_path
from ..errors import ArgumentError, OutputPathError

log = logging.getLogger(__name__)

#: what the TotalCapture-layout generator writes at the top of OUT
TC_ENTRIES = ("calibration.cal", "imu", "gyro_mag", "vicon", "mattes", "_synth_truth")
#: what the Human3.6M generator writes at the top of OUT (besides ``S{n}/MyPoseFeatures`` and
#: ``S{n}/MySegmentsMat``)
H36M_FILES = ("camera-parameters.json", "cameras.h5", "_synth_truth")
H36M_SUBJECT_DIRS = ("MyPoseFeatures", "MySegmentsMat")
#: the records the generators leave (relative to OUT): a folder without one was not written by
#: them (it may be a real dataset), so nothing in it is ever deleted or overwritten
RECORDS = ("_synth_truth/generation.json", "_synth_truth/h36m.json")


def _written(out: Path) -> list[Path]:
    """The entries of ``out`` a generator (either layout) writes."""
    found = [out / n for n in (*TC_ENTRIES, *H36M_FILES) if (out / n).exists()]
    if (out / RECORDS[1]).is_file():  # the calibration's licences, copied by the Human3.6M generator
        found += sorted(p for p in out.glob("LICENSE*") if p.is_file())
    for d in sorted(out.glob("S*")):
        if d.is_dir() and d.name[1:].isdigit():
            found += [d / n for n in H36M_SUBJECT_DIRS if (d / n).exists()]
    return sorted(set(found))


def _recorded(out: Path, record: str) -> Any:
    try:
        return json.loads((out / record).read_text(encoding="utf-8")).get("request")
    except (OSError, ValueError, AttributeError):
        return None


def check_out_dir(out_dir: Any, name: str = "out_dir") -> Path:
    """``out_dir`` as a Path, checked before a generator writes anything: DTypeError unless it is
    a ``str`` or ``os.PathLike``, ArgumentError naming ``name`` when it is empty, and
    :class:`~deepfuse.errors.OutputPathError` (an ArgumentError and an ``OSError``: exit 1 on the
    command line) naming ``name`` and the path when it names an existing file or a dangling link,
    lies below a file, or no file can be made there (a probe file in the nearest existing folder,
    made and removed at once: :func:`deepfuse._atomic.check_writable`). An existing folder, or
    one that can be created, passes. Writes nothing that stays."""
    out = as_path(out_dir, name, "folder")
    if os.fspath(out_dir) == "":
        raise ArgumentError(f"{name}: expected a folder, got an empty path")
    for p in (out, *out.parents):
        if p.is_dir():
            break
        if p.exists() or p.is_symlink():
            what = "a file, not a folder" if p.exists() else "a dangling link"
            where = f"{out}" if p == out else f"{out}: {p}"
            raise OutputPathError(f"{name}: {where} is {what}; choose a folder to write into")
    from .._atomic import check_writable

    return check_writable(out, name)


def record_start(out: Path, request: dict, record: str) -> None:
    """Write the generator's record ``record`` (relative to ``out``) holding only ``request``
    (and ``"complete": false``), before the generator writes any data; the generator replaces it
    with the full record when it has written everything."""
    from .._atomic import atomic_write_json

    path = out / record
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, {"request": request, "complete": False}, indent=1, sort_keys=True)


def prepare(out: Path, request: dict, record: str, overwrite: bool | None) -> None:
    """Check (and with ``overwrite`` clear) OUT before a generator writes ``request`` into it.

    record : the generator's JSON record (relative to OUT) whose ``request`` key holds the
        request that produced the folder. overwrite : True: delete what the generators wrote
        there first; False: :class:`~deepfuse.errors.OutputPathError` if OUT holds another
        dataset (exit 1 on the command line); None (the library's
        default, kept for callers that regenerate in place): a warning instead of the error.
    """
    if not out.is_dir():
        return
    written = _written(out)
    if not written:
        return
    from .pipeline import argument_name

    where = argument_name("out_dir", "out_dir")  # "OUT" for the command line
    names = ", ".join(str(p.relative_to(out)) for p in written[:8]) + (", ..." if len(written) > 8 else "")
    if not any((out / r).is_file() for r in RECORDS):
        raise OutputPathError(
            f"{where}: {out}: holds {names} but no record of deepfuse synth ({' or '.join(RECORDS)}), so it may be "
            "a real dataset: nothing was written or deleted. Choose an empty folder for the synthetic data"
        )
    same = _recorded(out, record) == json.loads(json.dumps(request))
    if overwrite:
        if same:
            return
        log.warning("%s: deleting the previously generated data (%s)", out, ", ".join(p.name for p in written))
        for p in written:
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
        for d in {p.parent for p in written if p.parent != out}:
            if d.is_dir() and not any(d.iterdir()):
                d.rmdir()
        return
    if same:
        return
    how = argument_name("overwrite", "the Python API's overwrite=True")  # "--overwrite" for the command line
    msg = (
        f"{out}: already holds another generated dataset ({names}); writing into it would mix old and new "
        "data (stale sequences, a camera with both a video and a PNG folder). Choose an empty folder, or "
        f"delete those entries first ({how} does that, and deletes nothing else)"
    )
    if overwrite is None:
        log.warning("%s; files of the same names are replaced", msg)
        return
    raise OutputPathError(f"{where}: {msg}")
