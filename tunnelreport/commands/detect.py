"""``tunnelreport detect``: cracks and water inlets on a flight log, or crack masks for a folder of images."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from tunnelreport.commands._common import CrackContrast, MaxCrackGsd

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
# 100 MP: larger than any inspection camera we target (the paper's rig is 12-20 MP), small enough
# that a float32 working copy stays well under 1 GB.
DEFAULT_MAX_PIXELS = 100_000_000


def register(app: typer.Typer) -> None:
    app.command("detect")(detect)


def detect(
    flight: Annotated[Path | None, typer.Argument(help="Flight log: cracks and water inlets located on the lining "
                                                  "(chainage, ring, size, severity) into OUT/summary.json.")]
    = None,
    images: Annotated[
        Path | None, typer.Option("--images", help="Folder of images; one crack mask PNG is written per image.")
    ] = None,
    out: Annotated[Path, typer.Option("-o", "--out", help="Output folder.")] = Path("detect_out"),
    method: Annotated[str, typer.Option(help="Crack method: auto, classical or learned.")] = "auto",
    gsd_mm: Annotated[
        float | None, typer.Option("--gsd-mm", help="GSD in mm/px, to report crack sizes in mm.", min=0.0)
    ] = None,
    max_pixels: Annotated[int, typer.Option(help="Reject images that declare more pixels than this.")] = (
        DEFAULT_MAX_PIXELS),
    crack_contrast: CrackContrast = 0.88,
    max_crack_gsd: MaxCrackGsd = 5.0,
    json_out: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
) -> None:
    """Detect cracks and water inlets on a flight log (FLIGHT), or cracks on a folder of images.

    With FLIGHT: OUT/summary.json (counts per type and a defect list located by chainage and ring) and
    OUT/crops/. With --images DIR: writes OUT/<image stem>.png (255 = crack) for every image in
    DIR and OUT/cracks.json (per image: cracks with length and width, in px and, with --gsd-mm, mm).
    Unreadable or oversized inputs are reported and skipped; the others are still written (exit 2)."""
    from tunnelreport.commands._common import check_crack_options, out_dir
    from tunnelreport.errors import BadInput

    out_dir(out)
    check_crack_options(crack_contrast, max_crack_gsd)
    if images is None:
        if flight is None:
            raise BadInput("give a flight log, or --images DIR (a folder of images)")
        from tunnelreport.commands._common import emit_summary, progress
        from tunnelreport.defects.pipeline import DetectOptions, detect_flight

        if not flight.exists():
            raise BadInput(f"flight log not found: {flight}")
        opt = DetectOptions(method=method, crack_contrast=crack_contrast, max_crack_gsd_mm=max_crack_gsd)
        with progress() as bar:
            task = bar.add_task(f"detect {flight.name}", total=None)
            summary = detect_flight(flight, out, opt, lambda k, n: bar.update(task, completed=k, total=n))
        summary.pop("_defects", None)
        emit_summary(summary, None, json_out)
        if not summary.get("images_present"):
            raise BadInput(f"{flight}: no camera images in the log, nothing to detect (summary written to {out})")
        if not json_out:
            counts = summary.get("counts", {})
            typer.echo(f"{flight}: " + ", ".join(f"{v} {k}" for k, v in counts.items()) + f" -> {out}")
        return
    if not images.is_dir():
        raise BadInput(f"--images: not a folder: {images}")
    from tunnelreport.defects.cracks import parse_method

    _detect_folder(images, out, parse_method(method), gsd_mm, max_pixels, json_out, crack_contrast)


def _read_image(path: Path, max_pixels: int):
    """Decode ``path`` as BGR uint8 after checking its declared size; BadInput when it is no image."""
    import cv2
    import numpy as np
    from PIL import Image, UnidentifiedImageError

    from tunnelreport.errors import BadInput

    Image.MAX_IMAGE_PIXELS = None  # we apply our own limit below, from the header alone
    try:
        with Image.open(path) as im:
            w, h = im.size
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
        raise BadInput(f"{path}: not a readable image ({type(e).__name__})") from None
    if w * h > max_pixels:
        raise BadInput(f"{path}: declares {w} x {h} px, more than --max-pixels {max_pixels}")
    data = np.fromfile(str(path), np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if img is None:
        raise BadInput(f"{path}: image header is readable but its data is not")
    return img


def _detect_folder(images: Path, out: Path, method, gsd_mm: float | None, max_pixels: int, json_out: bool,
                   crack_contrast: float) -> None:
    import cv2

    from tunnelreport.atomic import atomic_path, write_json
    from tunnelreport.commands._common import emit_summary, progress
    from tunnelreport.defects.cracks import detect_cracks, measure_cracks
    from tunnelreport.errors import BadInput

    files = sorted(p for p in images.iterdir() if p.is_file() and not p.name.startswith("."))
    if not files:
        raise BadInput(f"--images: no files in {images}")
    out.mkdir(parents=True, exist_ok=True)
    rejected: list[str] = []
    per_image = []
    seen: dict[str, Path] = {}
    with progress() as bar:
        task = bar.add_task("detect", total=len(files))
        for path in files:
            bar.advance(task)
            if path.stem in seen:
                rejected.append(f"{path}: same stem as {seen[path.stem]}, its mask would overwrite")
                continue
            seen[path.stem] = path
            try:
                img = _read_image(path, max_pixels)
            except BadInput as e:
                rejected.append(str(e))
                continue
            res = detect_cracks(img, method=method)
            ok, buf = cv2.imencode(".png", res.mask)
            with atomic_path(out / f"{path.stem}.png") as tmp:
                tmp.write_bytes(buf.tobytes())
            cracks = measure_cracks(res, gsd_mm if gsd_mm is not None else 1.0, crack_contrast)
            per_image.append({
                "image": path.name, "mask": f"{path.stem}.png", "method": res.method.value,
                "crack_pixels": int((res.mask > 0).sum()),
                "cracks": [_crack_json(c, gsd_mm is not None) for c in cracks],
            })
    summary = {"images": per_image, "rejected": rejected, "gsd_mm_per_px": gsd_mm}
    write_json(out / "cracks.json", summary)
    if json_out:
        emit_summary(summary, None, True)
    if rejected:
        raise BadInput(f"{len(rejected)} of {len(files)} inputs rejected (others written to {out}); "
                       f"first: {rejected[0]}")


def _crack_json(c, in_mm: bool) -> dict:
    d = {"length_px": round(c.length_px, 2), "max_width_px": round(c.max_width_px, 2),
         "mean_width_px": round(c.mean_width_px, 2), "width_resolved": c.width_resolved, "bbox_px": list(c.bbox),
         "polyline_px": [[round(float(x), 1), round(float(y), 1)] for x, y in c.polyline_px]}
    if in_mm:
        d.update(length_mm=round(c.length_mm, 2), max_width_mm=round(c.max_width_mm, 3),
                 mean_width_mm=round(c.mean_width_mm, 3))
    return d
