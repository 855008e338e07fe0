"""The ``dsmnet`` command-line tool: one entry point, one module per subcommand.

Each subcommand lives in ``dsmnet_ros/tools/<module>.py`` and exposes
``add_arguments(parser: argparse.ArgumentParser) -> None`` and ``run(args) -> int``.
Modules are imported lazily, so ``dsmnet --help`` stays fast and a subcommand's heavy
dependencies (torch, rclpy) load only when it runs.
"""
from __future__ import annotations

import argparse
import importlib
import signal
import sys

from dsmnet_ros.errors import DsmnetError
from dsmnet_ros.threads import limit_blas_threads

#: subcommand -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "simulate": ("dsmnet_ros.tools.simulate",
                 "simulate LiDAR captures (HPMB protocol, vehicle scale) and training sets"),
    "replay": ("dsmnet_ros.tools.replay", "publish a rosbag2 / MCAP / ROS 1 bag into ROS 2 topics"),
    "refine-bag": ("dsmnet_ros.tools.refine_bag", "refine a bag offline with the refiner pipeline"),
    "refine-bags": ("dsmnet_ros.tools.refine_bags", "refine many bags in parallel on Ray (local or a cluster)"),
    "repair-bag": ("dsmnet_ros.tools.repair_bag",
                   "recover a recording that was cut off (an MCAP file or a rosbag2 directory)"),
    "convert-kitti": ("dsmnet_ros.tools.convert_kitti", "convert a KITTI odometry sequence to a rosbag2 MCAP"),
    "convert-frames": ("dsmnet_ros.tools.convert_frames", "convert PCD/PLY/NPY frames plus a poses file to a bag"),
    "train": ("dsmnet_ros.tools.train", "train the DSMNet model on simulated training sets"),
    "evaluate": ("dsmnet_ros.tools.evaluate", "evaluate the DSMNet model on held-out sets"),
    "benchmark": ("dsmnet_ros.tools.benchmark", "run the DSMNet vs classical comparison benchmark"),
}


class _OneLineParser(argparse.ArgumentParser):
    """argparse with its errors as one line (``dsmnet X: error: ...``), exit status 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


class Signalled(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised in the main thread so every ``with``/``finally`` unwinds and
    removes partial outputs (atomic writes, BagWriter staging) before the process exits."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _raise_signalled(signum: int, frame: object) -> None:
    from dsmnet_ros.io.atomic import defer_signal

    def stop() -> None:
        raise Signalled(signum)

    if not defer_signal(stop):  # not in the middle of committing an output: stop right here
        stop()


def _one_line(err: BaseException) -> str:
    if isinstance(err, OSError) and err.strerror:
        where = f": {err.filename}" if err.filename else ""
        return f"{err.strerror}{where}"
    return " ".join(str(err).split()) or type(err).__name__


def _load(name: str):
    module_name, _ = SUBCOMMANDS[name]
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        if err.name == module_name:
            return None
        raise


def build_parser() -> argparse.ArgumentParser:
    parser = _OneLineParser(prog="dsmnet", description="dsmnet_ros command-line tools")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_text) in SUBCOMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        limit_blas_threads()  # numpy's BLAS threads spin on the other core after each call
    except DsmnetError as err:
        print(f"dsmnet: error: {err}", file=sys.stderr)
        return 2
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in SUBCOMMANDS:
        parser = build_parser()
        if argv and argv[0] not in ("-h", "--help"):
            print(f"dsmnet: error: unknown command {argv[0]!r} (choose from {', '.join(SUBCOMMANDS)})",
                  file=sys.stderr)
            return 2
        parser.print_help()
        return 0
    name = argv[0]
    module = _load(name)
    if module is None:
        print(f"dsmnet: the '{name}' subcommand is not available in this build yet", file=sys.stderr)
        return 2
    from msgs_adapters import MsgsAdapterError

    parser = _OneLineParser(prog=f"dsmnet {name}", description=SUBCOMMANDS[name][1])
    module.add_arguments(parser)
    args = parser.parse_args(argv[1:])
    previous = {}
    # SIGINT is KeyboardInterrupt (the clean stop) even when the parent ignored it: a shell
    # script's background job ('dsmnet replay bag &') and everything it starts inherit SIGINT
    # ignored, and Python then never installs its handler, so Ctrl-C or 'kill -INT' did nothing.
    # The node (refiner) and 'ros2 bag play' handle SIGINT the same way, whatever they inherited.
    handlers = {signal.SIGINT: signal.default_int_handler, signal.SIGTERM: _raise_signalled,
                signal.SIGHUP: _raise_signalled}
    for signum, handler in handlers.items():
        try:
            previous[signum] = signal.signal(signum, handler)
        except ValueError:  # not the main thread (called from a test's worker): leave them
            pass
    try:
        return int(module.run(args) or 0)
    except (DsmnetError, MsgsAdapterError, OSError) as err:
        print(f"dsmnet {name}: error: {_one_line(err)}", file=sys.stderr)
        return 2
    except Signalled as err:
        print(f"dsmnet {name}: stopped by {err}; partial outputs removed", file=sys.stderr)
        return 128 + err.signum
    except KeyboardInterrupt:
        print(f"dsmnet {name}: interrupted; partial outputs removed", file=sys.stderr)
        return 130
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


if __name__ == "__main__":
    sys.exit(main())
