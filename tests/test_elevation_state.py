"""A state that knows the arm's commanded elevation (the default recipe's): one stored view, one
Q-table row per elevation; the learner files each transition by the elevation the actor sends or,
from a batch without it, by the episode's own rises; replicas, checkpoints and the greedy
controller read the rows alike, and a state's rows at elevations it was never seen at take the
values of its nearest seen one."""

from __future__ import annotations

import numpy as np
import pytest

from protocol.messages import CodebookUpdate, TransitionBatch, encode
from services.acch import ELEVATION_BANDS, Codebook, elevation_band
from services.learner.core import LearnerSettings, TabularLearner

VIEW = np.zeros(2100, np.float32)
VIEW[[10, 500, 1500]] = (0.5, 0.3, 0.2)


def batch(first_seq: int, steps, actions, elevations=None, episode: int = 0) -> TransitionBatch:
    """Rows of one episode, every state the same new view."""
    n = len(actions)
    columns = {} if elevations is None else {
        "elevation_deg": np.array(elevations[0], np.int16), "next_elevation_deg": np.array(elevations[1], np.int16)}
    return TransitionBatch(run_id="r", actor_id="a", first_seq=first_seq, episode_id=np.full(n, episode, np.int64),
                           step=np.array(steps, np.int32), state=np.full(n, -1, np.int32),
                           action=np.array(actions, np.int8), reward=np.zeros(n, np.float32),
                           next_state=np.full(n, -1, np.int32), terminated=np.zeros(n, bool),
                           truncated=np.zeros(n, bool), policy_version=np.zeros(n, np.int64),
                           new_acchs=VIEW[None].copy(), **columns)


def test_the_bands_and_rows_of_a_codebook():
    assert [elevation_band(e) for e in (0, 2.4, 5, 44.9, 85, 90, 95, -3)] == [0, 0, 1, 9, 17, 18, 18, 0]
    book = Codebook(2100, elevations=ELEVATION_BANDS)
    book.add(VIEW)
    book.add(VIEW * 0.5 + np.roll(VIEW, 7) * 0.5)
    assert book.n_rows == 2 * ELEVATION_BANDS
    assert book.row(1, 85.0) == ELEVATION_BANDS + 17 and book.row(-1, 85.0) == -1
    assert book.rows(np.array([0, 1]), np.array([0, 90])).tolist() == [0, 2 * ELEVATION_BANDS - 1]
    with pytest.raises(ValueError, match="give it"):
        book.row(0)
    with pytest.raises(ValueError, match="cannot change"):
        book.set_rule(book.metric, book.threshold, book.budget, 1, 1)
    with pytest.raises(ValueError, match="1 or 19"):
        Codebook(2100, elevations=7)
    plain = Codebook(2100)
    plain.add(VIEW)
    assert plain.n_rows == 1 and plain.row(0) == 0 and plain.row(0, 85.0) == 0   # the paper's state


def test_the_default_learner_files_one_view_at_each_elevation_apart():
    learner = TabularLearner(LearnerSettings(seed=0))
    assert learner.settings.algo == "hindsight" and learner.settings.state_elevations
    learner.apply(batch(0, [0, 1], [2, 0], ([75, 80], [80, 80])))
    assert learner.n_states == 1 and learner.n_rows == ELEVATION_BANDS
    visits = learner.visits.sum(1)
    assert visits[15] == 1 and visits[16] == 1 and visits.sum() == 2
    for algo in ("q", "mc", "dyna"):             # the paper's rules keep the paper's state
        assert not TabularLearner(LearnerSettings(algo=algo)).codebook.elevations > 1


def test_a_batch_without_elevations_is_filed_by_the_episodes_own_rises():
    """An actor that does not send the columns: the learner follows each episode from its
    first step (rise, turn, rise and turn: 0, 5, 5, 10), also across batches."""
    learner = TabularLearner(LearnerSettings(seed=0))
    learner.apply(batch(0, [0, 1], [2, 0]))
    learner.apply(batch(2, [2, 3], [3, 1]))
    visits = learner.visits.sum(1)
    assert visits[[0, 1, 2]].tolist() == [1, 2, 1] and visits.sum() == 4


def test_a_states_unseen_elevations_take_its_nearest_labelled_one():
    learner = TabularLearner(LearnerSettings(seed=0, q_init_scale=0.0))
    learner.apply(batch(0, [0], [2], ([85], [90])))
    labels = learner.hindsight
    labels.label_sum[17], labels.label_n[17] = [0.1, 0.2, 0.9, 0.3, 0.4], 1
    labels.label_sum[3], labels.label_n[3] = [0.5, 0.5, -1.0, 0.5, 0.5], 1
    learner.changed = True
    learner.plan()
    q = learner.q
    assert q[17].tolist() == pytest.approx([0.1, 0.2, 0.9, 0.3, 0.4])
    assert q[18].tolist() == pytest.approx(q[17].tolist()) and q[12].tolist() == pytest.approx(q[17].tolist())
    assert q[0].tolist() == pytest.approx([0.5, 0.5, -1.0, 0.5, 0.5]) and q[10].tolist() == q[0].tolist()


def test_replicas_and_checkpoints_read_the_rows_alike(tmp_path):
    from services.evaluation.policy import GreedyPolicy
    from services.learner import checkpoint, load_trained
    from services.sim_actor.replica import Replica

    learner = TabularLearner(LearnerSettings(seed=0))
    learner.apply(batch(0, [0, 1], [2, 2], ([80, 85], [85, 90])))
    book = learner.codebook
    replica = Replica("r", 2100)
    replica.on_codebook(encode(CodebookUpdate(run_id="r", first_id=0, acchs=book.acchs, total=1, metric=book.metric,
                                              threshold=book.threshold, budget=book.budget,
                                              elevations=book.elevations)))
    assert replica.codebook.elevations == ELEVATION_BANDS and replica.codebook.row(0, 85.0) == 17
    arrays, meta = learner.state_dict()
    path = checkpoint.save(tmp_path / "checkpoint.msgpack", arrays, {**meta, "version": 1})
    trained = load_trained(path)
    assert trained.codebook.elevations == ELEVATION_BANDS and trained.q.shape == (ELEVATION_BANDS, 5)
    # training learned the rows of the elevations the view was acted from: 80 and 85
    assert trained.learned is not None and np.flatnonzero(trained.learned).tolist() == [16, 17]
    assert np.array_equal(learner.trained().learned, trained.learned)     # the learner's own, as its checkpoint's
    policy = GreedyPolicy(trained)
    assert np.array_equal(policy.q_values(VIEW, 85.0), learner.q[17])
    resumed = TabularLearner(LearnerSettings(seed=0))
    resumed.load_state_dict(arrays, meta)
    assert resumed.q.tobytes() == learner.q.tobytes() and resumed.codebook.elevations == ELEVATION_BANDS
    # a checkpoint saved before states knew the elevation: one row per state, as it was trained
    old = {**meta, "settings": {k: v for k, v in meta["settings"].items() if k != "state_elevations"}}
    old_arrays = {**arrays, "q": arrays["q"][:1], "visits": arrays["visits"][:1],
                  "label_sum": arrays["label_sum"][:1], "label_n": arrays["label_n"][:1]}
    trained = load_trained(checkpoint.save(tmp_path / "old.msgpack", old_arrays, {**old, "version": 1}))
    assert trained.codebook.elevations == 1 and np.array_equal(GreedyPolicy(trained).q_values(VIEW), old_arrays["q"][0])
    resumed = TabularLearner(LearnerSettings(seed=0))
    resumed.load_state_dict(old_arrays, old)
    assert resumed.codebook.elevations == 1 and resumed.n_rows == 1


def test_the_controller_acts_on_the_nearest_state_learned_at_its_elevation():
    from services.evaluation.policy import KNOWN_VIEW, GreedyPolicy
    from services.learner import Trained

    other = np.zeros(2100, np.float32)
    other[[10, 700, 1900]] = (0.5, 0.3, 0.2)
    near = np.zeros(2100, np.float32)        # nearer the second view than the first
    near[[10, 700, 1500]] = (0.5, 0.3, 0.2)
    book = Codebook(2100, elevations=ELEVATION_BANDS)
    book.add(VIEW)
    book.add(other)
    assert book.match(near)[0] == 1
    q = np.zeros((2 * ELEVATION_BANDS, 5))
    q[:, 2] = np.arange(2 * ELEVATION_BANDS)
    learned = np.zeros(2 * ELEVATION_BANDS, bool)
    learned[[17, ELEVATION_BANDS + 8]] = True   # the first view learned at 85, the second at 40
    policy = GreedyPolicy(Trained(book, q, {}, learned))
    assert policy.state(near, 40.0) == 1 and policy.decide(near, elevation_deg=40.0)["row"] == ELEVATION_BANDS + 8
    assert policy.state(near, 85.0) == 0 and policy.decide(near, elevation_deg=85.0)["row"] == 17
    assert np.array_equal(policy.q_values(near, 85.0), q[17])
    assert policy.state(near, 60.0) == 1          # no state learned at 60: the nearest, as ever
    assert GreedyPolicy(Trained(book, q, {})).state(near, 85.0) == 1     # nothing recorded: every row counts
    # a learned state more than a state's width farther from the view than the nearest: another view
    far = GreedyPolicy(Trained(Codebook(2100, threshold=0.05, acchs=book.acchs, elevations=ELEVATION_BANDS), q, {},
                               learned))
    assert far.state(near, 85.0) == 1
    # a view more than KNOWN_VIEW widths from every state (0.4 from the nearest, the width 0.25): a
    # view training never saw, the nearest state's row, though the learned one lies within a width
    unknown = GreedyPolicy(Trained(Codebook(2100, threshold=0.25, acchs=book.acchs, elevations=ELEVATION_BANDS),
                                   q, {}, learned))
    assert 0.4 > KNOWN_VIEW * 0.25 and unknown.state(near, 85.0) == 1
    # the search: the nearest, and the nearest of some states, in one pass; and its refusals
    nearest, dist, among, among_dist = book.match_among(near, np.array([True, False]))
    assert (nearest, among) == (1, 0) and dist < among_dist and (nearest, dist) == book.match(near)
    assert book.match_among(near, np.array([False, False]))[2:] == (-1, float("inf"))
    with pytest.raises(ValueError, match="a boolean per stored state"):
        book.match_among(near, np.array([1, 0]))
    book.add(near)            # a state stored after the record (learned nowhere), the view itself:
    assert policy.state(near, 85.0) == 2 and policy.state(near, 60.0) == 2     # the learned one lies too far


def test_a_batch_with_elevations_out_of_range_is_refused_by_name():
    from protocol.messages import ProtocolError, decode
    for columns, reason in ((([0, 95], [5, 95]), "out_of_range"), (([0], [5]), "shape")):
        good = batch(0, [0, 1], [2, 2], ([0, 5], [5, 10]))
        bad = good.model_copy(update={"elevation_deg": np.array(columns[0], np.int16),
                                      "next_elevation_deg": np.array(columns[1], np.int16)})
        with pytest.raises(ProtocolError) as info:
            decode(encode(bad), TransitionBatch)
        assert info.value.reason == reason
