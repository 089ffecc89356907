"""`imp bench`: matcher speed and memory, IMP against EIMP, in one process; extraction per feature type."""

from __future__ import annotations

import click

from ..features import EXTRACTORS
from .common import stdout_console, user_errors


@click.command("bench")
@click.argument("images", nargs=-1, type=click.Path(exists=True, dir_okay=False))
@click.option("--keypoints", default="512,1024,2048,4096,8192", show_default=True,
              help="Comma-separated keypoint counts per image.")
@click.option("--modes", default="imp-all,imp,eimp", show_default=True,
              help="imp-all (every block), imp (early stop), eimp (early stop + adaptive pooling), "
                   "eimp-matchability (eimp, pooling candidates by matchability); with --features aliked also "
                   "lg-imp, lg-eimp (those procedures on LightGlue's network), lightglue (LightGlue's own procedure: "
                   "confidence exit and pruning) and lightglue-all (its 9 layers, no pruning), each followed by the "
                   "same final robust estimate.")
@click.option("--features", type=click.Choice(EXTRACTORS), default="rootsift",
              show_default=True, help="The features every mode matches (the keypoints are extracted once).")
@click.option("--runs", type=int, default=3, show_default=True, help="Timed runs after one warm-up (median).")
@click.option("--threads", type=int, default=None,
              help="Threads for torch and OpenCV (default: all cores; on a machine busy with other jobs 1 is "
                   "often faster, docs/performance.md).")
@click.option("--weights", type=click.Path(exists=True, dir_okay=False), default=None, help="Matcher weights.")
@click.option("--upscale", type=float, default=1.5, show_default=True,
              help="Enlarge the images first, so they give enough keypoints for the largest counts.")
@click.option("--extractors", default="all", show_default=True,
              help="Feature types whose extraction is timed, comma-separated; 'all': every type whose "
                   "weights are found; 'none': skip.")
@click.option("--extract-resize", type=int, default=1024, show_default=True,
              help="Long side the images are resized to for the extraction timings (as imp match --resize).")
@click.option("--extract-keypoints", type=int, default=2048, show_default=True,
              help="Keypoint budget for the extraction timings (as imp match --max-keypoints).")
@click.option("--kernels", default="fast", show_default=True,
              help="Comma-separated: fast (scaling-form Sinkhorn, fused attention), reference (the float32 path "
                   "they replaced). Both: every mode is timed with each, runs interleaved, and the table gives the "
                   "speed-up.")
@click.option("--precision", default=None,
              help="What the network blocks run in: fp32 (default), bf16, auto (bf16 only on a CPU with AMX or "
                   "AVX-512 BF16), or several comma-separated (e.g. fp32,bf16: each timed, runs interleaved; the "
                   "speed-up is then against the fp32 reference kernels).")
@click.option("--device", type=click.Choice(["cpu", "cuda", "auto"]), default="cpu", show_default=True,
              help="Where the matcher runs (auto: CUDA when available); the table names the GPU.")
@click.option("--json", "json_out", type=click.Path(dir_okay=False), default=None, help="Write the numbers here.")
@user_errors
def bench(images, keypoints, modes, features, runs, threads, weights, upscale, extractors, extract_resize,
          extract_keypoints, kernels, precision, device, json_out):
    """Time the matcher alone on one image pair, then each feature type's extraction.

    \b
    Example:
      imp bench --threads 2 --json bench.json        the bundled example pair
      imp bench a.jpg b.jpg --keypoints 1024,2048 --runs 5
      imp bench --keypoints 2048 --modes imp --extractors rootsift,aliked
      imp bench --keypoints 2048 --modes imp,eimp --kernels fast,reference --threads 1
      imp bench --keypoints 2048 --kernels fast,reference --precision fp32,bf16 --threads 2
      imp bench --device cuda --keypoints 2048,4096,8192,16384 --upscale 3
      imp bench --features aliked --keypoints 2048 --modes lightglue,lightglue-all,lg-imp,lg-eimp,imp,eimp
    """
    from rich.console import Console
    from rich.table import Table

    from ..errors import ImpError
    from ..evaluation.benchmark import default_pair, run_benchmark
    from ..io.results import write_json_atomic

    if len(images) not in (0, 2):
        raise ImpError("give two images, or none for the bundled example pair")
    image0, image1 = images if images else default_pair()
    try:
        counts = [int(k) for k in keypoints.split(",") if k.strip()]
    except ValueError:
        raise ImpError(f"--keypoints must be comma-separated integers, not {keypoints!r}") from None
    if extract_keypoints < 1 or extract_resize < 0:
        raise ImpError("--extract-keypoints must be positive and --extract-resize at least 0")
    chosen = extractors.strip().lower()
    extractor_names = None if chosen == "all" else [] if chosen == "none" else \
        [name.strip() for name in chosen.split(",") if name.strip()]
    paths = [k.strip().lower() for k in kernels.split(",") if k.strip()]
    precisions = [p.strip().lower() for p in (precision or "fp32").split(",") if p.strip()]
    unknown = [p for p in precisions if p not in ("auto", "fp32", "bf16")]
    if unknown or not precisions:
        raise ImpError(f"unknown precision {','.join(unknown) or precision!r}; use fp32, bf16, auto or a "
                       "comma-separated list of them")
    console = Console(stderr=True)
    report = run_benchmark(image0, image1, counts, [m.strip() for m in modes.split(",") if m.strip()], runs=runs,
                           threads=threads, weights=weights, upscale=upscale, progress=console.print,
                           extractors=extractor_names, extract_resize=extract_resize or None,
                           extract_keypoints=extract_keypoints, kernels=paths,
                           precision=precisions if len(precisions) > 1 else precisions[0], device=device,
                           features=features)

    both = len(set(paths)) > 1
    several = len({row.precision for row in report.rows}) > 1
    table = Table(title=f"matcher time per pair, {report.threads} threads, {report.precision}, {report.machine}, "
                        f"load {report.load_before:.1f} at start")
    columns = ["keypoints", "mode", *(["kernels"] if both else []), *(["precision"] if several else []),
               "median time", "CPU time", "x imp-all",
               *(["speed-up"] if both else []), "blocks run", "kept in last block", "matches", "peak RSS"]
    for col in columns:
        table.add_column(col, justify="right")
    for row in report.rows:
        ratio = report.ratio(row.mode, row.keypoints, kernels=row.kernels, precision=row.precision)
        speedup = report.speedup(row.mode, row.keypoints, row.precision) if row.kernels == "fast" else None
        table.add_row(str(row.keypoints), row.mode, *([row.kernels] if both else []),
                      *([row.precision] if several else []), f"{row.median_s:.3f} s",
                      f"{row.cpu_s:.3f} s", f"{ratio:.2f}" if ratio else "-",
                      *([f"{speedup:.2f}x" if speedup else "-"] if both else []),
                      f"{row.blocks:.1f}", f"{row.kept_last_block[0]} / {row.kept_last_block[1]}", str(row.matches),
                      f"{row.peak_rss_gb:.2f} GB")
    out = stdout_console()
    if not out.is_terminal:
        out.width = 150  # a file or pipe: do not squeeze the table into 80 columns
    out.print(table)
    click.echo(f"feature extraction: {report.extract_s:.3f} s per image ({report.image_size[0]}x{report.image_size[1]})")
    if report.extraction:
        extraction = Table(title=f"feature extraction per image, {report.threads} threads")
        for col in ("features", "image size", "keypoint budget", "keypoints", "median time"):
            extraction.add_column(col, justify="right")
        for timed in report.extraction:
            size = f"{timed.image_size[0]}x{timed.image_size[1]}"
            extraction.add_row(timed.features, size, str(timed.max_keypoints or "-"), f"{timed.keypoints:.0f}",
                               f"{timed.median_s:.3f} s")
        out.print(extraction)
    for name, reason in report.extraction_skipped.items():
        first = reason.split(";")[0]
        click.echo(f"{name} extraction: not timed ({first}; imp info says where weights are looked for)")
    if json_out:
        write_json_atomic(json_out, report.to_dict())
