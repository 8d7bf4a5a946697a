"""One module per ``edgecomp`` sub-command (see :mod:`edgecomp.cli`)."""
