"""Synthetic data: the paper's actions (:mod:`.actions`, :mod:`.reference`), one episode's simulation, rendering
and labels (:mod:`.episode`, :mod:`.labels`), many episodes over workers or Ray (:mod:`.generate`), and the
versioned on-disk format with its reader, writer, checks and repair (:mod:`.dataset`)."""
