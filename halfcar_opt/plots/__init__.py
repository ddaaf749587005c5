"""Figures: saving (:mod:`.figures`), damper laws, road profiles and run time histories."""
