"""``python -m app.cli``: what the ``bcserve`` console script runs."""

from app.cli import main

main()
