"""The front doors' command lines, built from tables.*_ARGUMENTS, and how they end: a bad
argument is one line and exit 2 (never argparse's usage block), and a failed run says its exit
code and what it means in its last line."""

from __future__ import annotations

import argparse
import sys

from snn_mh_contract.node_support import EXIT_CODES, EXIT_CONFIG_ERROR


class OneLineParser(argparse.ArgumentParser):
    """argparse, but an error is a single line: `[tool] --seed: invalid int value: 'abc'`."""

    def error(self, message: str):
        print(f"[{self.prog}] {message} (--help lists the options)", file=sys.stderr, flush=True)
        sys.exit(finish(self.prog, EXIT_CONFIG_ERROR))


def _kind(argument):
    """argparse's type for an Argument: its kind, with the kind's own message on a bad value."""
    kind = argument.kind
    if kind is str:
        return None

    def parse(text: str):
        try:
            return kind(text)
        except ValueError as exc:
            name = getattr(kind, "__name__", "value")
            raise argparse.ArgumentTypeError(
                str(exc) if kind not in (int, float) else f"invalid {name} value: {text!r}"
            ) from None

    parse.__name__ = getattr(kind, "__name__", "value")
    return parse


def parser(tool: str, arguments, description: str) -> OneLineParser:
    ap = OneLineParser(
        prog=tool, description=description, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    for a in arguments:
        options = dict(help=a.help, metavar=a.metavar)
        if a.repeat:
            options.update(action="append", default=[])
        else:
            default = a.default
            if default is not None and a.kind is not str:
                default = a.kind(default)
            options.update(default=default, required=a.required)
            if _kind(a):
                options["type"] = _kind(a)
            if a.choices:
                options["choices"] = a.choices
        ap.add_argument(a.option, *a.aliases, **options)
    return ap


def finish(tool: str, code: int) -> int:
    """The tool's exit code, and on failure a last line that names it and what it means
    (docs/faults.md): `make` ends with its own exit 2, so a reader learns the real one here."""
    if code:
        meaning = EXIT_CODES.get(code, "failed")
        print(f"[{tool}] exit code {code}: {meaning}", file=sys.stderr, flush=True)
    return code
