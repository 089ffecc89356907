"""The `imp` command: a click group with one module per command.

Adding a command takes one line at the bottom: `cli.add_command(<command>)`. Command modules
import only click (and `cli.common`) at module level and everything heavy (numpy, torch, the
library) inside their functions, so that `imp --version` and `imp --help` stay fast.
"""

from __future__ import annotations

import click

from .. import __version__
from .batch import batch
from .bench import bench
from .eval import eval_command
from .info import info
from .match import match
from .train import train_command
from .viz import viz

HELP = """Match local features between two images and estimate their two-view geometry
with IMP / EIMP (iterative matching and pose estimation, CVPR 2023).

\b
Examples:
  imp match a.jpg b.jpg                          summary of one pair
  imp match a.jpg b.jpg --K0 K.txt --K1 K.txt --out res.json
  imp viz res.json --iterations                  plot inliers and the per-block trace
  imp batch pairs.txt --images DIR --out OUT     many pairs, cached, resumable
  imp batch pairs.txt --images DIR --out OUT --colmap OUT/database.db
  imp eval SETDIR                                accuracy on pairs with ground truth
  imp train --data CACHE --out RUN --generate N  train the matcher on synthetic scenes
  imp bench --threads 2                          matcher speed and memory, IMP vs EIMP
  imp info                                       versions, devices, weight files

Run 'imp COMMAND --help' for the options of a command. Errors are one line on
stderr and exit status 1; `imp batch` exits with 2 when some pairs failed.
"""


@click.group(help=HELP, context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, "--version", "-V", prog_name="imp", message="%(prog)s (impcli) %(version)s")
def cli() -> None:
    pass


cli.add_command(match)
cli.add_command(batch)
cli.add_command(viz)
cli.add_command(eval_command)
cli.add_command(train_command)
cli.add_command(bench)
cli.add_command(info)
