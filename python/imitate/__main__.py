"""`python -m imitate ...` and the `imitate` command: the imitate command line."""

import sys


def main() -> None:
    import imitate

    sys.exit(imitate.cli(sys.argv[1:]))


if __name__ == "__main__":
    main()
