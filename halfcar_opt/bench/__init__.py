"""`bench`: engine speed against the baseline of CONVENTIONS §4."""
