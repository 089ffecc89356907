"""`imp compare REPORT...`: a paired bootstrap of the AUC gap between two methods or two weight files."""

from __future__ import annotations

import click

from .common import stdout_console, user_errors


@click.command("compare")
@click.argument("reports", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option("--set", "set_name", default=None, help="The set to compare on (needed when a report has several).")
@click.option("--methods", default="", metavar="A,B | M",
              help="A,B: two methods of one report, or A from the first and B from the second; M: in both "
                   "(needed when a set has several methods).")
@click.option("--resamples", type=click.IntRange(min=1), default=2000, show_default=True)
@click.option("--level", type=float, default=0.95, show_default=True, help="Interval level.")
@click.option("--seed", type=int, default=0, show_default=True)
@user_errors
def compare_command(reports: tuple[str, ...], set_name: str | None, methods: str, resamples: int, level: float,
                    seed: int) -> None:
    """Is one method really better than another on the same pairs? REPORTS are imp eval --json or
    imp validate --json reports: one (two methods), or two by two (a1 b1 a2 b2 ..., one set each;
    the gap is then that of the mean of the per-set AUCs).

    \b
    Examples:
      imp compare eval.json --set strecha_wide --methods eimp,nnrt
      imp compare old.json new.json --set strecha_wide --methods imp
      imp compare val_a.json val_b.json
      imp compare a_default.json b_default.json a_wide.json b_wide.json
    """
    from ..evaluation.paired import compare_reports

    names = [m.strip() for m in methods.split(",") if m.strip()]
    label_a, label_b, n, diffs = compare_reports(list(reports), set_name, names, num_resamples=resamples,
                                                 level=level, seed=seed)
    where = f"{set_name}, " if set_name else ""
    if len(reports) > 2:
        where = f"mean over {len(reports) // 2} sets, "
    console = stdout_console()
    console.print(f"{where}{n} pairs: a = {label_a}, b = {label_b}; AUC points, "
                  f"{resamples} paired resamples, {100 * level:g}% interval")
    for d in diffs:
        console.print(f"AUC@{d.threshold:g}: a - b = {100 * d.difference:+.1f}  [{100 * d.low:+.1f}, {100 * d.high:+.1f}]  "
                      f"a better in {100 * d.prob_a_better:.0f}% of resamples")
