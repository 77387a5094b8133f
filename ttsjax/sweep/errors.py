"""The errors of `ttsjax sweep`: user errors the CLI prints and exits 2 on."""

MAX_LISTED = 40                 # problems printed at most (GridError.problems has all)


class SweepError(Exception):
    """A user error of `ttsjax sweep` (the CLI prints it and exits 2)."""


class GridError(SweepError):
    """An invalid grid file: every problem found, each naming where it is."""

    def __init__(self, problems, source=None):
        self.problems = list(problems)
        self.source = source
        where = f"{source}: " if source is not None else ""
        if len(self.problems) == 1:
            super().__init__(f"{where}invalid grid: {self.problems[0]}")
        else:
            shown = self.problems[:MAX_LISTED] + ([f"... and {len(self.problems) - MAX_LISTED} more"]
                                                  if len(self.problems) > MAX_LISTED else [])
            super().__init__(f"{where}invalid grid ({len(self.problems)} problems):\n" +
                             "\n".join(f"  - {p}" for p in shown))


class SweepMismatchError(SweepError):
    """--out holds a sweep that the grid no longer describes (resuming it would mix different settings)."""
