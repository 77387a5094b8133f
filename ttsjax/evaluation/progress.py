"""A one-line progress bar on stderr (tqdm) for `ttsjax run` and `ttsjax sweep`: episodes finished, the decision
index of the running batch, elapsed time and an ETA. It turns itself off when the stream is not a terminal, so
log files get no carriage-return lines."""

from __future__ import annotations

import sys

from tqdm import tqdm


def is_terminal(stream) -> bool:
    isatty = getattr(stream, "isatty", None)
    return bool(isatty and isatty())


class Progress:
    """Call it as `progress(done, decision, active)` (the evaluator's progress callback: episodes finished,
    the running batch's decision index or None, episodes still flying); `close()` ends the line.
    enabled=False (--quiet), total 0 or a stream that is not a TTY: it writes nothing."""

    def __init__(self, total: int, enabled: bool, stream=None, label: str = ""):
        stream = sys.stderr if stream is None else stream
        self.total = total
        self.enabled = enabled and total > 0 and is_terminal(stream)
        self.bar = tqdm(total=total, file=stream, disable=not self.enabled, desc=label or None, unit="episode",
                        dynamic_ncols=True, leave=True)

    def restart(self, total: int, done: int = 0, label: str = ""):
        """Count a new batch of work (a sweep's next group): `total` episodes, `done` of them already."""
        self.total = total
        if self.enabled:
            self.bar.reset(total=total)
            self.bar.n = done
            self.bar.set_description_str(label or None, refresh=False)
            self.bar.refresh()

    def label(self, text: str):
        if self.enabled:
            self.bar.set_description_str(text, refresh=False)

    def __call__(self, done: int, decision, active):
        if not self.enabled:
            return
        self.bar.n = done
        self.bar.set_postfix_str(f"decision {decision:3d}, {active} flying" if decision is not None else "",
                                 refresh=False)
        self.bar.refresh()

    def close(self):
        self.bar.close()
