"""Datasets: YOLO format (data YAML, images, label txt), a Pascal VOC importer, and augmentation.

Every image and label file is checked once, up front (``scan``), so a bad file is reported with
its path and reason before training starts, never hours into it. Augmentations follow YOLOv8's
defaults: mosaic, random affine (translate, scale), HSV jitter, horizontal flip, letterbox. All
randomness comes from a generator seeded by (seed, epoch, index): runs are repeatable.
"""

from __future__ import annotations

import logging
import random
import shutil
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
import yaml

from .backends import PAD_VALUE  # the letterbox's grey, shared with inference

log = logging.getLogger(__name__)

IMG_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")


class DatasetError(ValueError):
    """A dataset file is unusable; carries the path and the reason."""

    def __init__(self, path: str | Path, reason: str) -> None:
        super().__init__(f"{path}: {reason}")
        self.path = str(path)
        self.reason = reason


class ImageError(DatasetError):
    """Empty, corrupt or unreadable image."""


class LabelError(DatasetError):
    """Missing, malformed or out-of-range label file."""


@dataclass
class DataSpec:
    """A parsed data YAML: class names and the image paths of each split."""

    names: tuple[str, ...]
    train: list[Path]
    val: list[Path]
    root: Path


def _list_images(p: Path) -> list[Path]:
    if p.is_dir():
        return sorted(x for x in p.rglob("*") if x.suffix.lower() in IMG_SUFFIXES)
    if not p.exists():
        raise DatasetError(p, "split does not exist (a relative split is from the YAML's 'path', else its folder)")
    if p.suffix == ".txt":  # a list file, one image path a line
        return [Path(line.strip()) if Path(line.strip()).is_absolute() else p.parent / line.strip()
                for line in p.read_text().splitlines() if line.strip()]
    raise DatasetError(p, "split is neither an image folder nor a .txt list")


def load_data_yaml(path: str | Path, splits: tuple[str, ...] = ("train", "val")) -> DataSpec:
    """Read an Ultralytics-style data YAML (``path``, ``train``, ``val``, ``names``), listing the
    images of ``splits`` only (``("val",)``: an evaluation, which needs no training images)."""
    path = Path(path)
    try:
        d = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise DatasetError(path, f"cannot read data YAML ({e})") from e
    if not isinstance(d, dict) or "names" not in d or "train" not in d:
        raise DatasetError(path, "data YAML needs at least 'train' and 'names'")
    root = Path(d.get("path") or path.parent)
    if not root.is_absolute():
        root = path.parent / root
    names = d["names"]
    names = tuple(names[k] for k in sorted(names)) if isinstance(names, dict) else tuple(names)
    def split(key: str) -> list[Path]:
        """A split is a folder, a .txt list, or a list of those (as Ultralytics allows)."""
        entries = d.get(key) or []
        entries = entries if isinstance(entries, list) else [entries]
        if not all(isinstance(e, str) for e in entries):
            raise DatasetError(path, f"'{key}' must be a path or a list of paths, got {d[key]!r}")
        return [img for e in entries for img in _list_images(root / e)]

    train = split("train") if "train" in splits else []
    val = split("val") if "val" in splits else []
    return DataSpec(names=names, train=train, val=val, root=root)


def label_path_for(img: Path) -> Path:
    """YOLO convention: .../images/<...>/x.png -> .../labels/<...>/x.txt."""
    parts = list(img.parts)
    for i in range(len(parts) - 1, -1, -1):
        if parts[i] == "images":
            parts[i] = "labels"
            break
    return Path(*parts).with_suffix(".txt")


def read_label_file(path: Path, nc: int) -> np.ndarray:
    """Parse a YOLO label file into (N, 5) float32 [cls, cx, cy, w, h] (normalised).

    An empty file means 'no objects'. A missing file is an error rather than silently a background
    image (a typo in a folder name would otherwise train on empty labels): ``LabelError`` names the
    file, and the line for a malformed row, a class id outside 0..nc-1, or coordinates outside [0, 1].
    """
    if not path.exists():
        raise LabelError(path, "missing label file (an empty file marks an image without objects)")
    rows = []
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise LabelError(path, f"cannot read as text ({e})") from e
    for ln, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        parts = line.split()
        if len(parts) != 5:
            raise LabelError(path, f"line {ln}: expected 5 numbers, got {len(parts)}")
        try:
            vals = [float(v) for v in parts]
        except ValueError as e:
            raise LabelError(path, f"line {ln}: not a number ({e})") from e
        c = vals[0]
        if not np.isfinite(c) or c != int(c) or not 0 <= c < nc:
            raise LabelError(path, f"line {ln}: class id {parts[0]} out of range 0..{nc - 1}")
        if not all(-0.01 <= v <= 1.01 for v in vals[1:]) or vals[3] <= 0 or vals[4] <= 0:
            raise LabelError(path, f"line {ln}: box {parts[1:]} is not a normalised xywh box")
        rows.append(vals)
    return np.array(rows, np.float32).reshape(-1, 5)


def read_image(path: Path) -> np.ndarray:
    """Read an image as 3-channel BGR uint8 (grayscale is expanded, alpha dropped, 16-bit scaled,
    EXIF orientation applied as image viewers and labelling tools show it). Raises ``ImageError``."""
    try:
        buf = np.fromfile(str(path), np.uint8)
    except OSError as e:
        raise ImageError(path, f"cannot read ({e})") from e
    if buf.size == 0:
        raise ImageError(path, "empty file")
    # IMREAD_COLOR applies EXIF orientation (IMREAD_UNCHANGED does not, so a phone photo's labels
    # would sit rotated against its pixels); ANYDEPTH keeps 16-bit depth for the scaling below
    img = cv2.imdecode(buf, cv2.IMREAD_COLOR | cv2.IMREAD_ANYDEPTH)
    if img is None:
        raise ImageError(path, "not a decodable image (corrupt or unknown format)")
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    if img.dtype != np.uint8:
        img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return img


@dataclass
class ScanReport:
    """What ``scan`` kept and what it refused (path -> reason)."""

    images: list[Path] = field(default_factory=list)
    labels: list[np.ndarray] = field(default_factory=list)
    errors: dict[str, str] = field(default_factory=dict)


def scan(images: list[Path], nc: int, strict: bool = False) -> ScanReport:
    """Check every image and label once. Bad files are counted and listed, or raised if ``strict``."""
    rep = ScanReport()
    for img in images:
        try:
            read_image(img)
            lab = read_label_file(label_path_for(img), nc)
        except DatasetError as e:
            if strict:
                raise
            log.warning("skipping %s", e)
            rep.errors[e.path] = e.reason
            continue
        rep.images.append(img)
        rep.labels.append(lab)
    return rep


# ---------------------------------------------------------------- Pascal VOC import

def parse_voc(xml_path: Path) -> tuple[str, int, int, list[tuple[str, float, float, float, float]]]:
    """Parse one VOC annotation: (filename, width, height, [(name, x1, y1, x2, y2), ...])."""
    try:
        root = ET.parse(xml_path).getroot()
        fn = root.findtext("filename") or xml_path.with_suffix(".png").name
        w = int(float(root.findtext("size/width")))
        h = int(float(root.findtext("size/height")))
        objs = []
        for o in root.iter("object"):
            bb = o.find("bndbox")
            objs.append((o.findtext("name").strip(), *(float(bb.findtext(k)) for k in ("xmin", "ymin", "xmax", "ymax"))))
    except (ET.ParseError, TypeError, ValueError, AttributeError) as e:
        raise LabelError(xml_path, f"malformed VOC XML ({e})") from e
    if w <= 0 or h <= 0:
        raise LabelError(xml_path, f"image size {w}x{h} is not positive")
    return fn, w, h, objs


def import_voc(annotations: str | Path, images: str | Path, out: str | Path, names: tuple[str, ...] | None = None,
               val_fraction: float = 0.2, seed: int = 0) -> Path:
    """Convert a Pascal VOC dataset into YOLO format with a seeded train/val split.

    Writes ``out/images/{train,val}``, ``out/labels/{train,val}`` and ``out/data.yaml``; returns the
    YAML path. Classes are sorted by name unless ``names`` is given. Boxes (1-based inclusive pixel
    indices, as VOC writes them) become 0-based edges and are clipped to the image.
    """
    annotations, images, out = Path(annotations), Path(images), Path(out)
    xmls = sorted(annotations.glob("*.xml"))
    if not xmls:
        raise DatasetError(annotations, "no .xml annotations found")
    parsed = [(x, *parse_voc(x)) for x in xmls]
    if names is None:
        names = tuple(sorted({o[0] for *_, objs in parsed for o in objs}))
    idx = {n: i for i, n in enumerate(names)}
    order = list(range(len(parsed)))
    random.Random(seed).shuffle(order)
    n_val = max(1, round(len(order) * val_fraction))
    val_set = set(order[:n_val])
    for split in ("train", "val"):
        for sub in ("images", "labels"):
            d = out / sub / split
            if d.exists():
                shutil.rmtree(d)
            d.mkdir(parents=True)
    for i, (x, fn, w, h, objs) in enumerate(parsed):
        src = images / fn
        if not src.exists():
            raise DatasetError(src, f"image named by {x.name} does not exist")
        split = "val" if i in val_set else "train"
        shutil.copy2(src, out / "images" / split / src.name)
        lines = []
        for name, x1, y1, x2, y2 in objs:
            if name not in idx:
                raise LabelError(x, f"class {name!r} is not one of {names}")
            # VOC boxes are 1-based inclusive pixel indices: pixel xmin's left edge is xmin - 1
            x1, x2 = np.clip([x1 - 1, x2], 0, w)
            y1, y2 = np.clip([y1 - 1, y2], 0, h)
            if x2 - x1 < 1 or y2 - y1 < 1:
                continue
            lines.append(f"{idx[name]} {(x1 + x2) / 2 / w:.6f} {(y1 + y2) / 2 / h:.6f} "
                         f"{(x2 - x1) / w:.6f} {(y2 - y1) / h:.6f}")
        (out / "labels" / split / src.with_suffix(".txt").name).write_text("\n".join(lines) + ("\n" if lines else ""))
    data = {"path": str(out.resolve()), "train": "images/train", "val": "images/val",
            "names": {i: n for i, n in enumerate(names)}}
    yml = out / "data.yaml"
    yml.write_text(yaml.safe_dump(data, sort_keys=False))
    return yml


# ---------------------------------------------------------------- geometry and augmentation

def letterbox(img: np.ndarray, new: int | tuple[int, int] = 640, stride_pad: bool = False
              ) -> tuple[np.ndarray, float, tuple[float, float]]:
    """Resize keeping aspect, pad to ``new`` (h, w) with grey. Returns (image, ratio, (pad_w, pad_h)).

    A box in the output maps back by (x - pad_w) / ratio.
    """
    nh, nw = (new, new) if isinstance(new, int) else new
    h, w = img.shape[:2]
    r = min(nh / h, nw / w)
    rh, rw = round(h * r), round(w * r)
    if (rh, rw) != (h, w):
        img = cv2.resize(img, (rw, rh), interpolation=cv2.INTER_LINEAR)
    dw, dh = (nw - rw) / 2, (nh - rh) / 2
    top, left = round(dh - 0.1), round(dw - 0.1)
    out = cv2.copyMakeBorder(img, top, nh - rh - top, left, nw - rw - left, cv2.BORDER_CONSTANT,
                             value=(PAD_VALUE,) * 3)
    return out, r, (float(left), float(top))


def augment_hsv(img: np.ndarray, rng: np.random.Generator, hgain: float, sgain: float, vgain: float) -> np.ndarray:
    """Random hue/saturation/value gains through lookup tables (no per-pixel Python)."""
    if not (hgain or sgain or vgain):
        return img
    r = rng.uniform(-1, 1, 3) * (hgain, sgain, vgain) + 1
    hue, sat, val = cv2.split(cv2.cvtColor(img, cv2.COLOR_BGR2HSV))
    x = np.arange(256, dtype=np.float32)
    lut_h = ((x * r[0]) % 180).astype(np.uint8)
    lut_s = np.clip(x * r[1], 0, 255).astype(np.uint8)
    lut_v = np.clip(x * r[2], 0, 255).astype(np.uint8)
    hsv = cv2.merge((cv2.LUT(hue, lut_h), cv2.LUT(sat, lut_s), cv2.LUT(val, lut_v)))
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)


def random_affine(img: np.ndarray, boxes: np.ndarray, rng: np.random.Generator, out_size: int,
                  translate: float, scale: float, border: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random scale + translation about the image centre, output ``out_size`` square.

    ``boxes`` are (N, 4) xyxy pixels of ``img``; ``border`` < 0 crops a mosaic canvas (Ultralytics'
    convention). Returns (image, boxes, keep mask of the input boxes).
    """
    h, w = img.shape[:2]
    C = np.eye(3)
    C[0, 2], C[1, 2] = -w / 2, -h / 2
    S = np.eye(3)
    s = rng.uniform(1 - scale, 1 + scale)
    S[0, 0] = S[1, 1] = s
    T = np.eye(3)
    T[0, 2] = rng.uniform(0.5 - translate, 0.5 + translate) * out_size
    T[1, 2] = rng.uniform(0.5 - translate, 0.5 + translate) * out_size
    M = T @ S @ C
    out = cv2.warpAffine(img, M[:2], (out_size, out_size), borderValue=(PAD_VALUE,) * 3)
    if len(boxes) == 0:
        return out, boxes.reshape(0, 4), np.zeros(0, bool)
    corners = boxes[:, [0, 1, 2, 1, 2, 3, 0, 3]].reshape(-1, 2)  # 4 corners per box
    xy = (np.c_[corners, np.ones(len(corners))] @ M[:2].T).reshape(-1, 4, 2)
    new = np.c_[xy[..., 0].min(1), xy[..., 1].min(1), xy[..., 0].max(1), xy[..., 1].max(1)]
    new = np.clip(new, 0, out_size)
    keep = box_candidates(boxes * s, new)
    return out, new[keep], keep


def box_candidates(before: np.ndarray, after: np.ndarray, wh_thr: float = 2, ar_thr: float = 100,
                   area_thr: float = 0.1) -> np.ndarray:
    """Keep boxes still > wh_thr px, with >area_thr of their (scaled) area visible, and sane aspect."""
    w1, h1 = before[:, 2] - before[:, 0], before[:, 3] - before[:, 1]
    w2, h2 = after[:, 2] - after[:, 0], after[:, 3] - after[:, 1]
    ar = np.maximum(w2 / (h2 + 1e-16), h2 / (w2 + 1e-16))
    return (w2 > wh_thr) & (h2 > wh_thr) & (w2 * h2 / (w1 * h1 + 1e-16) > area_thr) & (ar < ar_thr)


def xywhn_to_xyxy(lab: np.ndarray, w: float, h: float, padw: float = 0, padh: float = 0) -> np.ndarray:
    """Normalised xywh (N, 4) -> pixel xyxy with an offset."""
    out = np.empty_like(lab)
    out[:, 0] = w * (lab[:, 0] - lab[:, 2] / 2) + padw
    out[:, 1] = h * (lab[:, 1] - lab[:, 3] / 2) + padh
    out[:, 2] = w * (lab[:, 0] + lab[:, 2] / 2) + padw
    out[:, 3] = h * (lab[:, 1] + lab[:, 3] / 2) + padh
    return out


class Augment:
    """YOLOv8's default augmentation gains."""

    def __init__(self, mosaic: float = 1.0, translate: float = 0.1, scale: float = 0.5, fliplr: float = 0.5,
                 hsv_h: float = 0.015, hsv_s: float = 0.7, hsv_v: float = 0.4) -> None:
        self.mosaic, self.translate, self.scale, self.fliplr = mosaic, translate, scale, fliplr
        self.hsv = (hsv_h, hsv_s, hsv_v)


class YoloDataset(torch.utils.data.Dataset):
    """Images + YOLO labels, cached in memory after ``scan``; items are (CHW uint8 tensor, (N, 5) labels).

    Labels out are [cls, cx, cy, w, h] normalised to the output image.
    """

    def __init__(self, images: list[Path], nc: int, imgsz: int = 640, augment: Augment | None = None,
                 seed: int = 0, strict: bool = False) -> None:
        rep = scan(images, nc, strict)
        if not rep.images:
            raise DatasetError(images[0].parent if images else "<empty>", "no usable images")
        self.files, self.labels, self.errors = rep.images, rep.labels, rep.errors
        self.imgsz, self.aug, self.seed, self.epoch = imgsz, augment, seed, 0
        self.mosaic_on = augment is not None and augment.mosaic > 0
        self._cache: list[np.ndarray | None] = [None] * len(self.files)

    def __len__(self) -> int:
        return len(self.files)

    def set_epoch(self, epoch: int) -> None:
        """Reseed augmentation for ``epoch`` (repeatable runs, also after resume)."""
        self.epoch = epoch

    def _load(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Image resized so its long side is imgsz, and pixel xyxy boxes with class (N, 5)."""
        if self._cache[i] is None:
            img = read_image(self.files[i])
            h, w = img.shape[:2]
            r = self.imgsz / max(h, w)
            if r != 1:
                img = cv2.resize(img, (round(w * r), round(h * r)), interpolation=cv2.INTER_LINEAR)
            self._cache[i] = img
        img = self._cache[i]
        h, w = img.shape[:2]
        lab = self.labels[i]
        return img, np.c_[lab[:, :1], xywhn_to_xyxy(lab[:, 1:], w, h)]

    def _mosaic(self, i: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        s = self.imgsz
        xc, yc = (int(v) for v in rng.uniform(s / 2, 3 * s / 2, 2))
        idx = [i, *rng.integers(0, len(self), 3)]
        canvas = np.full((2 * s, 2 * s, 3), PAD_VALUE, np.uint8)
        out = []
        for k, j in enumerate(idx):
            img, lab = self._load(int(j))
            h, w = img.shape[:2]
            if k == 0:  # top-left
                x1a, y1a, x2a, y2a = max(xc - w, 0), max(yc - h, 0), xc, yc
                x1b, y1b, x2b, y2b = w - (x2a - x1a), h - (y2a - y1a), w, h
            elif k == 1:  # top-right
                x1a, y1a, x2a, y2a = xc, max(yc - h, 0), min(xc + w, 2 * s), yc
                x1b, y1b, x2b, y2b = 0, h - (y2a - y1a), min(w, x2a - x1a), h
            elif k == 2:  # bottom-left
                x1a, y1a, x2a, y2a = max(xc - w, 0), yc, xc, min(2 * s, yc + h)
                x1b, y1b, x2b, y2b = w - (x2a - x1a), 0, w, min(y2a - y1a, h)
            else:  # bottom-right
                x1a, y1a, x2a, y2a = xc, yc, min(xc + w, 2 * s), min(2 * s, yc + h)
                x1b, y1b, x2b, y2b = 0, 0, min(w, x2a - x1a), min(y2a - y1a, h)
            canvas[y1a:y2a, x1a:x2a] = img[y1b:y2b, x1b:x2b]
            lab = lab.copy()
            lab[:, [1, 3]] += x1a - x1b
            lab[:, [2, 4]] += y1a - y1b
            out.append(lab)
        lab = np.concatenate(out)
        lab[:, 1:] = np.clip(lab[:, 1:], 0, 2 * s)
        return canvas, lab

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        s = self.imgsz
        rng = np.random.default_rng((self.seed, self.epoch, i))
        a = self.aug
        if a is not None and self.mosaic_on and rng.random() < a.mosaic:
            img, lab = self._mosaic(i, rng)
            img, boxes, keep = random_affine(img, lab[:, 1:], rng, s, a.translate, a.scale)
            lab = np.c_[lab[keep, :1], boxes]
        else:
            img, lab = self._load(i)
            img, r, (pw, ph) = letterbox(img, s)
            lab = lab.copy()
            lab[:, [1, 3]] = lab[:, [1, 3]] * r + pw
            lab[:, [2, 4]] = lab[:, [2, 4]] * r + ph
            if a is not None:
                img, boxes, keep = random_affine(img, lab[:, 1:], rng, s, a.translate, a.scale)
                lab = np.c_[lab[keep, :1], boxes]
        if a is not None:
            img = augment_hsv(img, rng, *a.hsv)
            if rng.random() < a.fliplr:
                img = np.ascontiguousarray(img[:, ::-1])
                lab[:, [1, 3]] = s - lab[:, [3, 1]]
        # xyxy pixels -> normalised xywh
        out = np.zeros((len(lab), 5), np.float32)
        if len(lab):
            out[:, 0] = lab[:, 0]
            out[:, 1] = (lab[:, 1] + lab[:, 3]) / 2 / s
            out[:, 2] = (lab[:, 2] + lab[:, 4]) / 2 / s
            out[:, 3] = (lab[:, 3] - lab[:, 1]) / s
            out[:, 4] = (lab[:, 4] - lab[:, 2]) / s
        chw = torch.from_numpy(np.ascontiguousarray(img[:, :, ::-1].transpose(2, 0, 1)))  # BGR -> RGB
        return chw, torch.from_numpy(out)


def collate(batch: list[tuple[torch.Tensor, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Stack images; concatenate labels with their image index (the loss's batch format)."""
    imgs = torch.stack([b[0] for b in batch])
    labs = [b[1] for b in batch]
    idx = torch.cat([torch.full((len(l),), i, dtype=torch.float32) for i, l in enumerate(labs)])
    lab = torch.cat(labs) if labs else torch.zeros(0, 5)
    return {"img": imgs, "cls": lab[:, 0], "bboxes": lab[:, 1:], "batch_idx": idx}
