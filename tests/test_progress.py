"""Progress in a log: whole lines with done/total, elapsed, rate and ETA; a bar only on a
terminal (issue 13, item 12)."""

import io

import pytest

from dexjax.progress import LineProgress, iterate, progress


class _Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def test_lines_every_quarter_with_rate_and_eta():
    clock, out = _Clock(), io.StringIO()
    with LineProgress(8, "evaluate latent", unit="episodes", file=out, every=0.25,
                      clock=clock) as bar:
        for i in range(8):
            clock.t += 2.0  # 0.5 episodes/s
            bar.update()
            if i == 4:
                bar.set_postfix(loss="0.25")
    assert out.getvalue().splitlines() == [
        "evaluate latent: 0/8 episodes",
        "evaluate latent: 2/8 episodes (25%), 4 s elapsed, 0.5 episodes/s, ETA 12 s",
        "evaluate latent: 4/8 episodes (50%), 8 s elapsed, 0.5 episodes/s, ETA 8 s",
        "evaluate latent: 6/8 episodes (75%), 12 s elapsed, 0.5 episodes/s, ETA 4 s, loss=0.25",
        "evaluate latent: 8/8 episodes (100%), 16 s elapsed, 0.5 episodes/s, ETA 0 s, loss=0.25",
    ]
    assert "\r" not in out.getvalue()


def test_a_resumed_run_counts_its_rate_from_where_it_started_and_closes_with_the_last_count():
    clock, out = _Clock(), io.StringIO()
    bar = LineProgress(1000, "vae", initial=600, unit="steps", file=out, every=0.5, clock=clock)
    clock.t += 10.0
    bar.update(100)  # 700 < 1000: no line yet
    bar.close()
    assert out.getvalue().splitlines() == [
        "vae: 600/1000 steps",
        "vae: 700/1000 steps (70%), 10 s elapsed, 10 steps/s, ETA 30 s"]
    with pytest.raises(ValueError, match="total = 0, every = 0.1; expected total >= 1"):
        LineProgress(0, "x", file=out)


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def test_a_bar_on_a_terminal_lines_elsewhere_nothing_when_disabled():
    from tqdm.auto import tqdm

    assert isinstance(progress(5, "a", file=io.StringIO()), LineProgress)
    bar = progress(5, "a", file=_Terminal())
    assert isinstance(bar, tqdm) and not bar.disable
    bar.close()
    quiet = io.StringIO()
    with progress(5, "a", disable=True, file=quiet) as bar:
        bar.update(5)
    assert quiet.getvalue() == ""
    assert list(iterate(iter("abc"), 0, "unknown total")) == ["a", "b", "c"]
