"""C2T reward layer (captions, judges, scorer, wrapper)."""
