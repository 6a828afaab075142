"""One-off measurements and analyses, each run as ``python -m bench.experiments.<name>``
(index: bench/experiments/README.md). ``make bench`` runs none of them."""
