"""The ``arcs`` command.

Sub-commands live next to the code they drive and are loaded lazily, so
``arcs --help`` is fast and one broken optional stage does not take the
others down.  The CLI only parses arguments and calls library functions.

Every :class:`~arcs.errors.ArcsError` becomes one line on stderr,
``arcs: error: <message>``, and exit status 2, with no traceback.
"""

from __future__ import annotations

import importlib
import logging
import sys

import click

from arcs import __version__
from arcs.errors import ArcsError

# name -> "module:attribute" of a click.Command
COMMANDS = {
    "inspect": ("arcs.inspect", "inspect_cmd", "Summarise the streams of a session."),
    "decode": ("arcs.io.decode", "decode_cmd", "Decode one .rec stream to CSV or Parquet."),
    "simulate": ("arcs.sim.cli", "simulate_cmd", "Simulate a survey session from a scene."),
    "process": ("arcs.survey", "process_cmd", "Process a session into clearances."),
    "report": ("arcs.report.cli", "report_cmd", "Re-render the report of a processed folder."),
    "export-mat": ("arcs.report.cli", "export_mat_cmd", "Write scans and results to MATLAB .mat."),
    "batch": ("arcs.batch", "batch_cmd", "Process many sessions on Dask."),
    "log": ("drivers.logger", "log_cmd", "Record a survey session from live sensors."),
    "emulate": ("drivers.emulate", "emulate_cmd", "Serve a session as emulated sensors."),
}


class LazyGroup(click.Group):
    def list_commands(self, ctx):
        return sorted(COMMANDS)

    def get_command(self, ctx, name):
        if name not in COMMANDS:
            return None
        module, attr, _ = COMMANDS[name]
        try:
            return getattr(importlib.import_module(module), attr)
        except (ImportError, AttributeError) as err:
            if isinstance(err, ModuleNotFoundError) and err.name and not module.startswith(err.name):
                raise

            @click.command(name, help=COMMANDS[name][2] + " (not available in this build)")
            def missing():
                raise ArcsError(f"'{name}' is not available in this build")

            return missing

    def format_commands(self, ctx, formatter):
        rows = [(n, COMMANDS[n][2]) for n in self.list_commands(ctx)]
        with formatter.section("Commands"):
            formatter.write_dl(rows)


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="arcs")
@click.option("-v", "--verbose", count=True, help="More log output on stderr (-vv for debug).")
@click.option("-q", "--quiet", is_flag=True, help="No progress bars, warnings only.")
@click.pass_context
def cli(ctx, verbose, quiet):
    """ARCS: automatic road clearance surveying."""
    level = logging.WARNING if quiet or not verbose else (logging.INFO if verbose == 1 else logging.DEBUG)
    logging.basicConfig(level=level, stream=sys.stderr,
                        format="%(levelname)s %(name)s: %(message)s")
    ctx.ensure_object(dict)
    ctx.obj["quiet"] = quiet


def main(argv=None) -> None:
    """Entry point: run the CLI, turning user errors into exit status 2."""
    try:
        cli.main(args=argv, prog_name="arcs", standalone_mode=False)
    except ArcsError as err:
        click.echo(f"arcs: error: {err}", err=True)
        sys.exit(2)
    except click.exceptions.Abort:
        click.echo("arcs: aborted", err=True)
        sys.exit(130)
    except click.ClickException as err:
        err.show()
        sys.exit(err.exit_code)
    except KeyboardInterrupt:
        click.echo("arcs: interrupted", err=True)
        sys.exit(130)
    except BrokenPipeError:
        sys.exit(0)
    sys.exit(0)


if __name__ == "__main__":
    main()
