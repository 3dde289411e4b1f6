"""``python -m cmmvision`` runs the command-line interface."""

from cmmvision.cli import main

if __name__ == "__main__":
    main()
