"""Writing results so that nothing half-written is ever left in the output folder."""
from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import tempfile
from pathlib import Path


def json_safe(x):
    """Replace inf/nan by None (JSON has neither) recursively."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    return x


def write_text_atomic(path, text: str):
    """Write ``text`` to ``path`` through a temporary file and a rename: a reader (or a
    resumed run) sees the old file or the new one, never half of it."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_npz_atomic(path, **arrays):
    """``np.savez`` through a temporary file and a rename (see :func:`write_text_atomic`)."""
    import numpy as np

    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def first_difference(old: dict, new: dict):
    """The first key of ``new`` whose value differs from ``old``'s (compared as sorted JSON),
    or None: how a resumed run finds the option that changed. Where both values are tables
    the key goes down to the first entry that differs (``"config.controller.k1"``)."""
    for key, value in new.items():
        before = old.get(key)
        if json.dumps(before, sort_keys=True) != json.dumps(value, sort_keys=True):
            if isinstance(before, dict) and isinstance(value, dict):
                inner = first_difference(before, value)
                # a key only the old table has: the table is where they differ
                return key if inner is None else f"{key}.{inner}"
            return key
    return None


def value_at(table: dict, path: str):
    """The value at a dotted ``path`` of :func:`first_difference` (None where absent)."""
    for key in path.split("."):
        if not isinstance(table, dict):
            return None
        table = table.get(key)
    return table


def write_json(path, obj):
    Path(path).write_text(json.dumps(json_safe(obj), indent=2, allow_nan=False) + "\n")


@contextlib.contextmanager
def staged_output(out_dir):
    """Yield a fresh staging folder beside ``out_dir``; on success its files are moved into
    ``out_dir`` (each by an atomic rename), on any error the staging folder is removed and
    ``out_dir`` is left as it was."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"--out {out_dir}: exists and is not a directory")
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    try:
        yield stage
        out.mkdir(exist_ok=True)
        for item in sorted(stage.iterdir()):
            target = out / item.name
            if target.is_dir():   # a folder of an earlier run (os.replace needs it gone)
                shutil.rmtree(target)
            os.replace(item, target)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
