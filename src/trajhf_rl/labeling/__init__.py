"""Blind pairwise human judgments (BOE): studies in SQLite and a small local web server."""
