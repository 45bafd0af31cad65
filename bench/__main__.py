"""``python -m bench`` and the ``bench`` command: the CLI, and a Ctrl-C while it is still starting as one line.

The CLI's imports take a noticeable fraction of a second; a Ctrl-C then (an impatient operator, a
terminal's process group) would end in a KeyboardInterrupt traceback from deep inside an import.
Nothing has been opened or moved at that point: it ends with one line and exit 130 (128 + SIGINT).
"""

import sys

EXIT_INTERRUPTED = 130  # the shell's code for a process ended by SIGINT


def interrupted(when: str) -> None:
    sys.stderr.write(f"error: interrupted (Ctrl-C) {when}\n")
    sys.exit(EXIT_INTERRUPTED)


def main() -> None:
    try:
        from .cli import main as cli_main
    except KeyboardInterrupt:
        interrupted("while starting; nothing was run")
    cli_main()


if __name__ == "__main__":
    main()
