"""The ``stereo-rcnn`` console script.

Each subcommand is one module of :mod:`stereo_rcnn.commands` with two functions:
``add_arguments(parser)`` and ``run(args) -> int``; it parses its flags and calls the library
(geometry/, model/, export/, service/). This file imports a subcommand's module only when that
subcommand runs, so ``serve``/``detect``/``evaluate``/``oracle``/``synth`` work in an install
without torch.

Errors: any ``ValueError`` (the project's input errors derive from it, and so does
:class:`geometry.errors.UsageError`), ``FileNotFoundError``, ``NotADirectoryError`` or
``IsADirectoryError`` raised by a subcommand is printed as one line and exits with code 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from geometry.version import __version__

# subcommand -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("stereo_rcnn.commands.synth", "render a synthetic stereo dataset in KITTI layout"),
    "train": ("stereo_rcnn.commands.train", "train a Stereo R-CNN preset"),
    "predict": ("stereo_rcnn.commands.predict", "run the whole pipeline over a KITTI-layout folder"),
    "evaluate": ("stereo_rcnn.commands.evaluate", "KITTI metrics (AP 2D/AOS/BEV/3D, R11 and R40)"),
    "oracle": ("stereo_rcnn.commands.oracle", "geometry alone on measurements derived from ground truth"),
    "diagnose": ("stereo_rcnn.commands.diagnose", "AP with one group of network outputs replaced by ground truth"),
    "fit-confidence": ("stereo_rcnn.commands.fit_confidence", "fit a model's 3D confidence on labelled frames (into its ONNX metadata)"),
    "gate-backends": ("stereo_rcnn.commands.gate_backends", "the accuracy gate of the inference backends (recorded for --backend auto)"),
    "export": ("stereo_rcnn.commands.export", "checkpoint to one ONNX graph (optionally int8)"),
    "import-official": ("stereo_rcnn.commands.import_official", "the authors' released KITTI weights -> a checkpoint"),
    "quantize": ("stereo_rcnn.commands.quantize", "the int8 graph of an exported ONNX model (for --backend onnxruntime-int8)"),
    "serve": ("stereo_rcnn.commands.serve", "serve the REST API"),
    "ray-serve": ("stereo_rcnn.commands.ray_serve", "serve the REST API with N replicas on a Ray cluster (extra: ray)"),
    "detect": ("stereo_rcnn.commands.detect", "detect 3D boxes in one stereo pair (local or via --url)"),
}


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit code 2
        self.exit(2, f"{self.prog}: error: {message}\n")


def _peek_subcommand(argv: list[str]) -> str | None:
    for tok in argv:
        if not tok.startswith("-"):
            return tok
    return None


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    parser = _Parser(prog="stereo-rcnn", description="Stereo R-CNN: 3D car detection from a stereo pair")
    parser.add_argument("--version", action="version", version=f"stereo-rcnn {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    chosen = _peek_subcommand(argv)
    for name, (module, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == chosen:
            try:
                mod = importlib.import_module(module)
            except ImportError as exc:
                parser.exit(2, f"stereo-rcnn {name}: unavailable in this install ({exc}); "
                               f"install the extra it needs, e.g. pip install 'stereo-rcnn[train]' or 'stereo-rcnn[ray]'\n")
            mod.add_arguments(p)
            p.set_defaults(_module=mod)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return int(args._module.run(args) or 0)
    except (ValueError, FileNotFoundError, NotADirectoryError, IsADirectoryError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"stereo-rcnn {args.command}: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"stereo-rcnn {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
