"""``python -m station``: the same as the ``station`` console script (for a venv without its bin/ on PATH)."""

from station.cli import main

if __name__ == "__main__":
    main()
