"""Results do not depend on the batch size or on resuming: every discrete outcome (termination, success,
oracle success, collision, decisions, stop index, chosen candidate of every decision) is identical; positions
and NE differ by float rounding only (XLA vectorises a batch's reductions differently for different batch
sizes), within the bound stated in docs/results.md, measured by `measure()` below:

    PYTHONPATH=$PWD python tests/test_batch_invariance.py      # batch sizes 1, 4, 16, 64 and a resume
"""

import numpy as np
import pyarrow as pa
import pytest

from ttsjax.evaluation import loop as EV
from ttsjax.evaluation import metrics as M
from ttsjax.evaluation import results as R
from ttsjax.world import episodes

CONFIG = EV.EvalConfig(proposer="surrogate", p_max=2, s_max=2, engine="rigid", resolution=8, max_decisions=12,
                       decision_time=3.0)
# docs/results.md: positions (and so NE) move by float rounding (measured <= 1.6e-5 m); unchosen candidates
# can move more (0.70 m measured at batch 16: a rounding flip in a clearance shortening), so they are not bounded
POSITION_BOUND_M = 1e-3


def outcome(ev, eps):
    """Per episode: (discrete outcome, final position, candidates) from one run of `eps`."""
    recs, tables = [], []
    for r, t in ev.run(eps, ev.default_params()):
        recs += r
        tables.append(t)
    return summarise(recs, pa.concat_tables(tables))


def summarise(recs, table):
    pe = M.per_episode(recs, ("SR", "OSR", "NE"))
    chosen = {}
    cands = {}
    for row in table.select(["episode_id", "step", "chosen", "candidates"]).to_pylist():
        chosen.setdefault(row["episode_id"], {})[row["step"]] = row["chosen"]
        cands.setdefault(row["episode_id"], {})[row["step"]] = np.array(row["candidates"])
    out = {}
    for i, r in enumerate(recs):
        steps = sorted(chosen[r.episode_id])
        discrete = (r.termination, bool(pe["SR"][0][i]), bool(pe["OSR"][0][i]), r.collision, r.decisions,
                    r.stop_index, tuple(chosen[r.episode_id][k] for k in steps))
        out[r.episode_id] = (discrete, r.path, float(pe["NE"][0][i]),
                             np.stack([cands[r.episode_id][k] for k in steps]))
    return out


def differences(a, b):
    """(discrete outcomes that differ, max |path difference| m, max |NE difference| m, max |candidate| m)."""
    assert sorted(a) == sorted(b)
    bad = [k for k in a if a[k][0] != b[k][0]]
    ok = [k for k in a if k not in bad]
    path = max((np.max(np.abs(a[k][1] - b[k][1])) for k in ok), default=0.0)
    ne = max((abs(a[k][2] - b[k][2]) for k in ok), default=0.0)
    cand = max((np.max(np.abs(a[k][3] - b[k][3])) for k in ok), default=0.0)
    return bad, float(path), float(ne), float(cand)


@pytest.fixture(scope="module")
def eps():
    return episodes.load_split("ci_ts")


def test_discrete_outcomes_do_not_depend_on_the_batch_size(eps):
    runs = {b: outcome(EV.Evaluator(EV.EvalConfig(**{**CONFIG.__dict__, "batch_size": b})), eps) for b in (1, 3)}
    bad, path, ne, cand = differences(runs[1], runs[3])
    assert bad == []
    assert path <= POSITION_BOUND_M and ne <= POSITION_BOUND_M


def test_discrete_outcomes_do_not_depend_on_resuming(eps, tmp_path):
    ev = EV.Evaluator(EV.EvalConfig(**{**CONFIG.__dict__, "batch_size": 3}))
    full = outcome(ev, eps)

    def stop_after_first_part(done, decision, active):
        if decision is None and done >= 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        EV.evaluate(eps, ev.config, out_dir=tmp_path, evaluator=ev, progress=stop_after_first_part)
    EV.evaluate(eps, ev.config, out_dir=tmp_path, evaluator=ev, resume=True)
    table, dec, _ = R.read_run(tmp_path)
    resumed = summarise(R.records_from_table(table), dec)
    bad, path, ne, cand = differences(full, resumed)
    assert bad == []
    assert path <= POSITION_BOUND_M and ne <= POSITION_BOUND_M


def measure(sizes=(1, 4, 16, 64), splits=("ci_ts", "ci_uo"), resume_batch=4):
    """Prints the differences of every batch size, and of a run interrupted after its first part and resumed
    (at `resume_batch`), against batch size 1."""
    import tempfile

    eps = [e for s in splits for e in episodes.load_split(s)]
    base = None
    for b in sizes:
        ev = EV.Evaluator(EV.EvalConfig(**{**CONFIG.__dict__, "batch_size": b}))
        got = outcome(ev, eps)
        base = base or got
        print(f"batch {b:3d}: discrete differ {differences(base, got)[0]}, path / NE / candidates max |diff| m "
              f"{differences(base, got)[1:]}", flush=True)
    ev = EV.Evaluator(EV.EvalConfig(**{**CONFIG.__dict__, "batch_size": resume_batch}))
    with tempfile.TemporaryDirectory() as tmp:
        def stop(done, decision, active):
            if decision is None and done >= resume_batch:
                raise KeyboardInterrupt

        try:
            EV.evaluate(eps, ev.config, out_dir=tmp, evaluator=ev, progress=stop)
        except KeyboardInterrupt:
            pass
        EV.evaluate(eps, ev.config, out_dir=tmp, evaluator=ev, resume=True)
        table, dec, _ = R.read_run(tmp)
        got = summarise(R.records_from_table(table), dec)
        print(f"resume at batch {resume_batch}: {differences(base, got)}")


if __name__ == "__main__":
    measure()
