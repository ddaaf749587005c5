"""The seed paper's study: numerics (:mod:`.study`) and figures, tables, report (:mod:`.report`)."""
