"""``python -m modhub``: the same CLI as the ``modhub`` console script."""

from modhub.cli import main

if __name__ == "__main__":
    main()
