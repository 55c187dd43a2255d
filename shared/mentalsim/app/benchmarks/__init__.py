"""``mentalsim bench ...``: one module per benchmark, each recorded in docs/benchmarks.md."""
