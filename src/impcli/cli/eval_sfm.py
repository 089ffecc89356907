"""`imp eval --sfm SCENE...`: the reconstruction half of imp eval (see impcli.reconstruction.evaluate)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from ..errors import ImpError


def run_sfm(scenes: list[Path], methods: str | None, matcher: dict[str, Any], out: Path | None, intrinsics: str,
            json_path: Path | None, console: Any, quiet: bool) -> None:
    """Reconstruct and score every scene with every method, print the tables, write the JSON."""
    from ..io.results import write_json_atomic
    from ..reconstruction.evaluate import SFM_METHODS, evaluate_sfm, parse_sfm_methods, print_sfm_table

    try:
        chosen = parse_sfm_methods(methods) if methods else list(SFM_METHODS)

        def started(scene: str, method: str) -> None:
            if not quiet:
                console.print(f"{scene}: {method} ...")

        rows = evaluate_sfm(scenes, chosen, matcher=matcher, out=out, intrinsics=intrinsics, on_start=started)
        if json_path is not None:
            write_json_atomic(json_path, {"sfm": [row.to_dict() for row in rows]})
    except ImpError as exc:
        raise click.ClickException(str(exc)) from None
    print_sfm_table(rows, console)
    if json_path is not None and not quiet:
        console.print(f"wrote {json_path}")
