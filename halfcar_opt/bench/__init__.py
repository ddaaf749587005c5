"""`bench`: engine speed against the baseline of docs/conventions.md §4."""
