"""A small reader and writer for PCD point-cloud files (PCL's format v0.7, ASCII and binary).

Header lines (``VERSION FIELDS SIZE TYPE COUNT WIDTH HEIGHT VIEWPOINT POINTS DATA``) describe
packed records; ``DATA ascii`` is whitespace-separated text, ``DATA binary`` the records back to
back, little-endian. ``binary_compressed`` (LZF) is refused with a clear error. Points with a
non-finite coordinate (PCL's way to mark "no return" in organised clouds) are dropped on read.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.calib.errors import PcdError

_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("I", 1): "i1", ("I", 2): "<i2", ("I", 4): "<i4",
          ("I", 8): "<i8", ("U", 1): "u1", ("U", 2): "<u2", ("U", 4): "<u4", ("U", 8): "<u8"}
_HEADER_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")
MAX_HEADER_BYTES = 64 * 1024


@dataclass
class PcdCloud:
    """Points of a PCD file: ``xyz`` (N, 3) float32 and every other field by name, (N,) or (N, count)."""

    xyz: np.ndarray
    fields: dict[str, np.ndarray]
    viewpoint: tuple[float, ...] = (0, 0, 0, 1, 0, 0, 0)

    def __len__(self) -> int:
        return int(self.xyz.shape[0])


def _parse_header(raw: bytes, source: str) -> tuple[dict[str, list[str]], int]:
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0 or end > MAX_HEADER_BYTES:
            raise PcdError(source, "header has no DATA line")
        line = raw[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        key = key.upper()
        if key not in _HEADER_KEYS:
            raise PcdError(source, f"unknown header line {line!r}")
        header[key] = vals
        if key == "DATA":
            return header, pos


def _ints(vals: list[str], key: str, source: str) -> list[int]:
    try:
        return [int(v) for v in vals]
    except ValueError:
        raise PcdError(source, f"{key} {' '.join(vals)}: not whole numbers") from None


def _record_dtype(h: dict[str, list[str]], source: str) -> tuple[np.dtype, list[str], list[int]]:
    for key in ("FIELDS", "SIZE", "TYPE"):
        if key not in h:
            raise PcdError(source, f"header lacks {key}")
    names = h["FIELDS"]
    counts = _ints(h.get("COUNT", ["1"] * len(names)), "COUNT", source)
    sizes = _ints(h["SIZE"], "SIZE", source)
    if any(c < 1 for c in counts):
        raise PcdError(source, f"COUNT {h['COUNT']}: every field needs a count >= 1")
    if not (len(names) == len(h["SIZE"]) == len(h["TYPE"]) == len(counts)):
        raise PcdError(source, f"FIELDS, SIZE, TYPE and COUNT differ in length: {names}, {h['SIZE']}, "
                               f"{h['TYPE']}, {counts}")
    parts = []
    for i, (name, size, typ, count) in enumerate(zip(names, sizes, h["TYPE"], counts)):
        code = _TYPES.get((typ.upper(), size))
        if code is None:
            raise PcdError(source, f"field {name!r}: TYPE {typ} SIZE {size} is not a PCD type")
        if name in ("x", "y", "z") and count != 1:
            raise PcdError(source, f"field {name!r} has COUNT {count}; a coordinate is one number per point")
        label = name if name != "_" else f"_pad{i}"  # PCL pads with fields named "_"
        parts.append((label, code, (count,)) if count > 1 else (label, code))
    try:
        dtype = np.dtype(parts)
    except (TypeError, ValueError) as exc:
        raise PcdError(source, f"fields {names}: {exc}") from exc
    return dtype, [p[0] for p in parts], counts


def parse_pcd(raw: bytes, source: str = "<pcd>") -> PcdCloud:
    """Decode PCD bytes (ASCII or binary). Raises :class:`PcdError` naming ``source`` and the defect."""
    h, offset = _parse_header(raw, source)
    dtype, labels, _counts = _record_dtype(h, source)
    for axis in "xyz":
        if axis not in labels:
            raise PcdError(source, f"no {axis!r} field (fields: {h['FIELDS']})")
    try:
        width = int(h.get("WIDTH", ["0"])[0])
        height = int(h.get("HEIGHT", ["1"])[0])
        n = int(h["POINTS"][0]) if "POINTS" in h else width * height
    except (ValueError, IndexError) as exc:
        raise PcdError(source, f"WIDTH/HEIGHT/POINTS: {exc}") from exc
    if n < 0:
        raise PcdError(source, f"POINTS {n} is negative")
    mode = (h["DATA"] or ["?"])[0].lower()
    body = raw[offset:]
    if mode == "binary":
        need = n * dtype.itemsize
        if len(body) < need:
            raise PcdError(source, f"binary data holds {len(body)} bytes, {n} points need {need}")
        rec = np.frombuffer(body, dtype=dtype, count=n)
    elif mode == "ascii":
        flat_dtype = [(lab, dtype[lab].base.str) for lab in labels]
        per = sum(int(np.prod(dtype[lab].shape)) if dtype[lab].shape else 1 for lab in labels)
        try:
            values = np.array(body.split(), dtype=np.float64)
        except ValueError as exc:
            raise PcdError(source, f"ASCII data is not numeric: {exc}") from exc
        if values.size < n * per:
            raise PcdError(source, f"ASCII data holds {values.size} numbers, {n} points x {per} need {n * per}")
        values = values[: n * per].reshape(n, per)
        rec = np.zeros(n, dtype=dtype)
        col = 0
        for lab, _ in flat_dtype:
            k = int(np.prod(dtype[lab].shape)) if dtype[lab].shape else 1
            rec[lab] = values[:, col] if k == 1 else values[:, col:col + k]
            col += k
    elif mode == "binary_compressed":
        raise PcdError(source, "DATA binary_compressed (LZF) is not supported; save as binary or ascii")
    else:
        raise PcdError(source, f"DATA {mode!r} is not ascii, binary or binary_compressed")
    xyz = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float32)
    keep = np.isfinite(xyz).all(axis=1)
    fields = {lab: np.ascontiguousarray(rec[lab][keep]) for lab in labels
              if lab not in ("x", "y", "z") and not lab.startswith("_pad")}
    try:
        vp = tuple(float(v) for v in h.get("VIEWPOINT", ["0", "0", "0", "1", "0", "0", "0"]))
    except ValueError as exc:
        raise PcdError(source, f"VIEWPOINT: {exc}") from exc
    return PcdCloud(np.ascontiguousarray(xyz[keep]), fields, vp)


def read_pcd(path: str | Path) -> PcdCloud:
    """Read a PCD file; :class:`PcdError` names the path when it is missing or malformed."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise PcdError(str(p), f"cannot read: {exc.strerror or exc}") from exc
    return parse_pcd(raw, str(p))


def write_pcd(path: str | Path, xyz: np.ndarray, intensity: np.ndarray | None = None,
              binary: bool = True) -> None:
    """Write points (and an optional intensity) as PCD v0.7, binary or ASCII."""
    xyz = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
    names, cols = ["x", "y", "z"], [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if intensity is not None:
        intensity = np.asarray(intensity, dtype=np.float32).reshape(-1)
        if len(intensity) != len(xyz):
            raise PcdError(str(path), f"{len(intensity)} intensities for {len(xyz)} points")
        names.append("intensity")
        cols.append(("intensity", "<f4"))
    rec = np.zeros(len(xyz), dtype=cols)
    rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    if intensity is not None:
        rec["intensity"] = intensity
    k = len(names)
    head = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
            f"FIELDS {' '.join(names)}\nSIZE {' '.join(['4'] * k)}\nTYPE {' '.join(['F'] * k)}\n"
            f"COUNT {' '.join(['1'] * k)}\nWIDTH {len(xyz)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
            f"POINTS {len(xyz)}\nDATA {'binary' if binary else 'ascii'}\n").encode("ascii")
    if binary:
        body = rec.tobytes()
    else:
        table = np.column_stack([rec[n].astype(np.float64) for n in names])
        lines = [" ".join(f"{v:.9g}" for v in row) for row in table.tolist()]
        body = ("\n".join(lines) + ("\n" if lines else "")).encode("ascii")
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_bytes(head + body)
