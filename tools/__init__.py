"""Research and release tools, apart from the product's packages: run from the repository root
as `python -m tools.<name>`. They may import the packages; the packages never import them
(tests/test_layering.py)."""
