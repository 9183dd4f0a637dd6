"""The slot as a privileged target on the cue frames' working-memory tokens: a diagnostic of whether a taught
bank entry is retrieved and used (``python -m benchmarks.mikasa.cue_target``; see ``__main__``)."""
