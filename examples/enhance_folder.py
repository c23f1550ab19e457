#!/usr/bin/env python3
"""Enhance a folder of dark photographs with UVLE-Net (or any method of the enhance stage).

    python examples/enhance_folder.py [IN_FOLDER] [OUT_FOLDER] [--method uvle|clahe|msrcr|...]

Writes OUT_FOLDER/<name>.png for every image and prints the mean brightness before and after.
Without IN_FOLDER, the real low-light photographs of ../shared/data/lowlight_photos/lime are used
when present. (`lowlight-mapper enhance` does the same from the shell, also for recordings.)
"""

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

from lowlight_mapper.config import replace
from lowlight_mapper.data import shared_data_dir
from lowlight_mapper.enhance.api import get_enhancer
from lowlight_mapper.enhance.config import EnhanceConfig
from lowlight_mapper.io.base import rgb_to_grey

EXTS = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("input", nargs="?")
    ap.add_argument("out", nargs="?", default="runs/example_enhance")
    ap.add_argument("--method", default="uvle", help="uvle | uvle-fast | msrcr | lime | clahe | gamma | ...")
    args = ap.parse_args()
    src = Path(args.input) if args.input else None
    if src is None:
        data = shared_data_dir()
        src = data / "lowlight_photos" / "lime" if data else None
        if src is None or not src.is_dir():
            print("give an IN_FOLDER of images", file=sys.stderr)
            return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    enhancer = get_enhancer(replace(EnhanceConfig(), method=args.method))
    for p in sorted(q for q in src.iterdir() if q.suffix.lower() in EXTS):
        bgr = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if bgr is None:
            print(f"  {p.name}: unreadable, skipped")
            continue
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        enhancer.reset()  # photographs are independent: no temporal smoothing across them
        grey_out, color_out = enhancer.enhance(rgb_to_grey(rgb), rgb)
        img = color_out if color_out is not None else grey_out
        cv2.imwrite(str(out / f"{p.stem}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR) if img.ndim == 3 else img)
        print(f"  {p.name}: mean {np.mean(rgb):6.1f} -> {np.mean(img):6.1f}")
    print(f"written to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
