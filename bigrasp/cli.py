"""Console entry point: hands sys.argv to the Rust CLI."""

import sys


def main() -> None:
    from bigrasp._native import main as native_main

    sys.exit(native_main(["bigrasp-pipeline", *sys.argv[1:]]))
