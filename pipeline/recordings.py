"""Writing RGB-D recordings in handpipe's own folder layout (see ``handpipe.stages.rgbd.frames``).

File writing lives in the pipeline layer; the stages only read recordings.
"""
from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .io import replace_path

if TYPE_CHECKING:  # for annotations only: the modules are imported inside the functions that use them
    import numpy as np

    from handpipe.stages.rgbd.intrinsics import Intrinsics


class RecordingWriter:
    """Write frames in handpipe's recording layout (see the module doc).

    >>> with RecordingWriter(folder, intrinsics, depth_scale=1000) as w:
    ...     w.write(color_rgb, depth_m, t=0.0, subject="S1", trial="grasp_03", open_hand=True)

    ``color_rgb``: (h, w, 3) uint8 RGB; ``depth_m``: (h, w) float metres (0 = no reading),
    quantised to ``1/depth_scale`` and clipped to the 16-bit range. ``frames.csv`` and
    ``intrinsics.json`` are written on ``close()`` (temp file + rename).
    """

    def __init__(self, folder: str | Path, intrinsics: Intrinsics, depth_scale: float = 1000.0,
                 color_jpeg_quality: int | None = None):
        self.root = Path(folder)
        self.intr = intrinsics
        self.depth_scale = float(depth_scale)
        # colour as JPEG (as video cameras stream it, ~10x smaller than noisy PNG); depth always lossless PNG
        self.jpeg_quality = color_jpeg_quality
        (self.root / "color").mkdir(parents=True, exist_ok=True)
        (self.root / "depth").mkdir(parents=True, exist_ok=True)
        self.rows: list[dict[str, Any]] = []

    def write(self, color_rgb: np.ndarray, depth_m: np.ndarray, t: float, **meta: Any) -> int:
        import cv2
        import numpy as np

        i = len(self.rows)
        h, w = depth_m.shape
        if color_rgb.shape != (h, w, 3) or color_rgb.dtype != np.uint8:
            raise ValueError(f"colour must be (h, w, 3) uint8 matching depth {depth_m.shape}, got {color_rgb.shape} {color_rgb.dtype}")
        if (self.intr.width, self.intr.height) not in ((w, h), (None, None)):
            raise ValueError(f"frame is {w}x{h}, intrinsics say {self.intr.width}x{self.intr.height}")
        raw = np.clip(np.round(np.nan_to_num(depth_m, nan=0.0) * self.depth_scale), 0, 65535).astype(np.uint16)
        cpath, dpath = f"color/{i:06d}.{'jpg' if self.jpeg_quality else 'png'}", f"depth/{i:06d}.png"
        # 4:4:4: no chroma subsampling, which would bleed the hue of few-pixel markers into their surround
        opts = [cv2.IMWRITE_JPEG_QUALITY, int(self.jpeg_quality), cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
                cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444] if self.jpeg_quality else []
        if not cv2.imwrite(str(self.root / cpath), cv2.cvtColor(color_rgb, cv2.COLOR_RGB2BGR), opts):
            raise OSError(f"could not write {self.root / cpath}")
        if not cv2.imwrite(str(self.root / dpath), raw):
            raise OSError(f"could not write {self.root / dpath}")
        row = {"frame": i, "t": float(t), "color": cpath, "depth": dpath}
        for k, v in meta.items():
            row[k] = int(bool(v)) if k == "open_hand" else v
        self.rows.append(row)
        return i

    def close(self) -> None:
        from handpipe.stages.rgbd.frames import LAYOUT_FORMAT

        cols = ["frame", "t", "color", "depth"]
        for r in self.rows:
            cols += [k for k in r if k not in cols]
        tmp = self.root / ".frames.csv.tmp"
        with open(tmp, "w", newline="") as f:
            wr = csv.DictWriter(f, fieldnames=cols)
            wr.writeheader()
            for r in self.rows:
                wr.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in cols})
        replace_path(tmp, self.root / "frames.csv")
        d = {"format": LAYOUT_FORMAT, "version": 1, "fx": self.intr.fx, "fy": self.intr.fy, "cx": self.intr.cx,
             "cy": self.intr.cy, "width": self.intr.width, "height": self.intr.height, "depth_scale": self.depth_scale}
        tmp = self.root / ".intrinsics.json.tmp"
        tmp.write_text(json.dumps(d, indent=1) + "\n")
        replace_path(tmp, self.root / "intrinsics.json")

    def __enter__(self) -> "RecordingWriter":
        return self

    def __exit__(self, *exc) -> None:
        if exc[0] is None:
            self.close()
