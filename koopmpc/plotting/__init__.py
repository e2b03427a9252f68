"""Figures (matplotlib, headless ``Agg``), one module per stage of the data flow.

Needs the ``plot`` extra. Every figure function takes an output path, writes a PNG and
returns the path, so the reproduction, the CLI and examples share one implementation.
"""
