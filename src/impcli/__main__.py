"""``python -m impcli ...``: the ``imp`` command, for environments where the script is not on PATH."""

from .cli.main import main

if __name__ == "__main__":
    main()
