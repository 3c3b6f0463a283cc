"""Data: BOP dataset I/O (:mod:`.bop`) and the torch training/evaluation Dataset (:mod:`.dataset`)."""
