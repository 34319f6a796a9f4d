"""The ``modhub`` command line: thin typer commands over :class:`modhub.Hub`.

One module per command group; each registers itself on the shared app when imported here.
A later group (``data``, ``train-*``, ``compose``, ``compat``, ``eval``, ``bench``) adds one
import line below.
"""

from __future__ import annotations

from modhub.cli import aliases as aliases  # alias set / rm
from modhub.cli import artifacts as artifacts  # push, pull, ls, show, rm, lineage
from modhub.cli import bench as bench  # bench speed
from modhub.cli import calibrate as calibrate  # bench calibrate
from modhub.cli import compose as compose  # compose, compat show/matrix/ls, eval, report
from modhub.cli import data as data  # data make / import / ls / show
from modhub.cli import db as db  # db upgrade / status
from modhub.cli import maintenance as maintenance  # verify, gc, export, import
from modhub.cli import pack as pack  # bench pack / unpack (a sweep carried between machines)
from modhub.cli import paper as paper  # bench paper (tables 3-7, section 5, figure 2)
from modhub.cli import quickstart as quickstart  # the guided walk-through (`make demo`)
from modhub.cli import reference as reference  # cli/REFERENCE.md generator
from modhub.cli import server as server  # serve, token create / ls / revoke, login
from modhub.cli import sweep as sweep  # sweep CONFIG (local pool or Ray)
from modhub.cli import train as train  # train-guidance, train-diffusion, train
from modhub.cli import zoo as zoo  # zoo ls / pull / build (the pretrained zoo)
from modhub.cli.app import app

__all__ = ["app", "main"]


def main() -> None:
    """Console entry point (``modhub``)."""
    app(prog_name="modhub")
