"""The learning suite: the service's learners at their defaults against Vowpal Wabbit's explorers.

Every learner meets every stream of the suite, in the same order, one decision and then (maybe later)
its reward per round, with no tuning: each runs at its defaults. The figure is the progressive mean
reward (the mean of every reward received). Rewards use common random numbers: each round draws the
reward of every action before anyone chooses, so two learners that take the same action get the same
reward.

The streams (``--seeds`` realisations each; seed ``s`` draws the stream and the learners' sampling)
-------------------------------------------------------------------------------------------------
* ``linear10``: 10 actions, 20 features ``x ~ N(0, I)``; action ``a`` pays 1 with probability
  ``sigmoid(4 (w_a . x + c_a) - 3)`` (bench/online.py's stream).
* ``interaction50``: 50 actions, 10 features; the reward in [-1, 1] is ``tanh(x' A_a x / 3)`` plus
  noise, clipped: quadratic in the context, which no linear learner models exactly.
* ``adf20``: 20 actions, each round new action features ``v_a ~ N(0, I_5)``; pays 1 with probability
  ``sigmoid(3 x' M v_a - 1)`` (``x`` 5 features): only the context x action interaction matters.
* ``food`` (Personalizer's tutorial shape, the issue's stream): user type (3) and time of day (4) as
  categorical context, 4 food actions with a categorical kind and a raw numeric ``calories`` in the
  hundreds; the food a (user, time) likes pays 1 with probability 0.9, others 0.1.
* ``digits``, ``iris``, ``breast_cancer`` (scikit-learn's bundled data, raw features: digits' pixels
  0-16, breast_cancer's from 0.001 to 4,000): one action per class, reward 1 for the right one; the
  data shuffled and passed several times.
* ``nonstationary``: ``linear10`` whose actions' models are permuted halfway.
* ``delayed``: ``linear10`` whose rewards arrive 0-100 rounds late, out of order.
* ``raw_scale``: ``linear10`` with feature ``j`` multiplied by ``10^u_j``, ``u_j ~ U(-3, 3)``.
* ``signed``: ``linear10`` with rewards in {-1, 1} instead of {0, 1}.

The learners
------------
* the service's, at their defaults (service/rl/learner.py): ``softmax_regression`` (the recommended
  one), ``policy_gradient``; and ``article``: the article's rule as a policy created with no settings
  used to learn (``learning_rate 0.1``, ``probability``, no baseline, theta at zeros). Streams of shared
  context use a ``/v1`` policy's maths (one head over the features plus a bias); ``adf20`` and ``food``
  use the rank-and-reward maths of Personalizer loops (hashed features of the JSON, every context
  namespace crossed with every action namespace, service/rl/hashing.py).
* Vowpal Wabbit 9, ``--cb_explore_adf -q ::`` (a constant feature is VW's own), at its defaults and
  with each explorer: ``vw epsilon`` (its default, epsilon 0.05), ``vw personalizer`` (Personalizer's
  default command line ``--epsilon 0.2 --power_t 0 -l 0.001 --cb_type mtr``), ``vw softmax``
  (``--softmax --lambda 10``), ``vw squarecb``, ``vw regcb``, ``vw bag`` (``--bag 5``), ``vw cover``
  (``--cover 5``). VW returns a distribution; this script samples it with its own generator and VW
  learns ``0:cost:probability`` of the chosen action, ``cost = -reward``.

What it prints: per stream, each learner's mean over seeds (and its sd); each learner's mean rank over
the streams (1 = best); and for the service's default, its wins and losses against every other learner:
a stream counts as a win (loss) when the paired t-test over seeds (same stream, same seeds) gives
p < 0.05 with a higher (lower) mean, as the Contextual Bandit Bake-off counts them (Bietti, Agarwal &
Langford, JMLR 2021). ``--json FILE`` writes every run's figure.

How to run (the ``bench`` extra holds Vowpal Wabbit and scikit-learn)::

    .venv-uv/bin/uv sync --locked --extra bench
    PYTHONPATH=$PWD .venv/bin/python bench/learning.py [--seeds 5] [--jobs 2] [--streams a,b] [--learners a,b]
"""

from __future__ import annotations

import sys
from pathlib import Path

# Run as a script, this file's folder comes first on sys.path, and its queue.py and http.py would
# shadow the standard library's: put the repository there instead (as bench/online.py does).
if sys.path and Path(sys.path[0] or ".").resolve() == Path(__file__).resolve().parent:
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import argparse
import contextlib
import json
import math
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from service.rl import ranking
from service.rl.hashing import Featurizer, HashedFeatures, flatten
from service.rl.learner import (
    DenseLearner,
    LearnerSettings,
    LearnerState,
    sparse_policy_gradient_update,
    sparse_regression_update,
)
from service.rl.policy import SoftmaxLinearPolicy
from service.rl.reinforce import DivergenceError, apply_update

FloatArray = np.ndarray


@dataclass(frozen=True)
class Round:
    """One round: the shared context, each action's own features (ADF streams), every action's reward."""

    context: FloatArray
    rewards: FloatArray
    action_features: FloatArray | None = None  # (K, m)
    delay: int = 0
    categorical: dict[str, str] | None = None  # food: the context as categories


@dataclass(frozen=True)
class Stream:
    name: str
    n_actions: int
    rounds: list[Round]


def _sigmoid(v: FloatArray) -> FloatArray:
    out: FloatArray = 1.0 / (1.0 + np.exp(-v))
    return out


def linear(seed: int, rounds: int = 3000, *, signed: bool = False, permute_half: bool = False,
           factors: FloatArray | None = None, delays: int = 0, name: str = "linear10") -> Stream:  # fmt: skip
    rng = np.random.default_rng(seed)
    k, d = 10, 20
    w = rng.normal(0, 1 / math.sqrt(d), (k, d))
    c = rng.normal(0, 0.5, k)
    perm = rng.permutation(k)
    out = []
    for t in range(rounds):
        x = rng.normal(size=d)
        p = _sigmoid(4 * (w @ x + c) - 3)
        if permute_half and t >= rounds // 2:
            p = p[perm]
        r = (rng.random() < p).astype(np.float64)
        if signed:
            r = 2 * r - 1
        delay = int(rng.integers(0, delays + 1)) if delays else 0
        out.append(Round(x if factors is None else x * factors, r, delay=delay))
    return Stream(name, k, out)


def interaction(seed: int, rounds: int = 3000) -> Stream:
    rng = np.random.default_rng(seed)
    k, d = 50, 10
    a = rng.normal(0, 1 / math.sqrt(d), (k, d, d))
    out = []
    for _ in range(rounds):
        x = rng.normal(size=d)
        mean = np.tanh(np.einsum("i,kij,j->k", x, a, x) / 3)
        out.append(Round(x, np.clip(mean + rng.normal(0, 0.3, k), -1, 1)))
    return Stream("interaction50", k, out)


def adf(seed: int, rounds: int = 3000) -> Stream:
    rng = np.random.default_rng(seed)
    k, d, m = 20, 5, 5
    big_m = rng.normal(0, 1 / math.sqrt(d), (d, m))
    out = []
    for _ in range(rounds):
        x, v = rng.normal(size=d), rng.normal(size=(k, m))
        p = _sigmoid(3 * (x @ big_m @ v.T) - 1)
        out.append(Round(x, (rng.random(k) < p).astype(np.float64), action_features=v))
    return Stream("adf20", k, out)


FOODS = (("pasta", "italian", 650.0), ("salad", "healthy", 180.0), ("burger", "fastfood", 820.0),
         ("soup", "healthy", 240.0))  # fmt: skip
USERS, TIMES = ("athlete", "student", "retiree"), ("morning", "noon", "evening", "night")


def food(seed: int, rounds: int = 1500) -> Stream:
    rng = np.random.default_rng(seed)
    liked = rng.integers(0, len(FOODS), (len(USERS), len(TIMES)))
    features = np.array([[cal] for _, _, cal in FOODS])
    out = []
    for _ in range(rounds):
        u, t = int(rng.integers(len(USERS))), int(rng.integers(len(TIMES)))
        p = np.where(np.arange(len(FOODS)) == liked[u, t], 0.9, 0.1)
        r = (rng.random(len(FOODS)) < p).astype(np.float64)
        onehot = np.zeros(len(USERS) + len(TIMES))
        onehot[u], onehot[len(USERS) + t] = 1.0, 1.0
        out.append(
            Round(onehot, r, action_features=features, categorical={"user": USERS[u], "time": TIMES[t]})
        )
    return Stream("food", len(FOODS), out)


def classification(name: str, seed: int, passes: int) -> Stream:
    from sklearn import datasets

    loader = {"digits": datasets.load_digits, "iris": datasets.load_iris,
              "breast_cancer": datasets.load_breast_cancer}[name]  # fmt: skip
    x, y = loader(return_X_y=True)
    k = int(y.max()) + 1
    rng = np.random.default_rng(seed)
    order = np.concatenate([rng.permutation(len(y)) for _ in range(passes)])
    return Stream(
        name, k, [Round(x[i].astype(np.float64), (np.arange(k) == y[i]).astype(np.float64)) for i in order]
    )


STREAMS: dict[str, Callable[[int], Stream]] = {
    "linear10": lambda s: linear(s),
    "interaction50": interaction,
    "adf20": adf,
    "food": food,
    "digits": lambda s: classification("digits", s, 3),
    "iris": lambda s: classification("iris", s, 20),
    "breast_cancer": lambda s: classification("breast_cancer", s, 5),
    "nonstationary": lambda s: linear(s, permute_half=True, name="nonstationary"),
    "delayed": lambda s: linear(s, delays=100, name="delayed"),
    "raw_scale": lambda s: linear(
        s, factors=10.0 ** np.random.default_rng(1000 + s).uniform(-3, 3, 20), name="raw_scale"
    ),
    "signed": lambda s: linear(s, signed=True, name="signed"),
}


# -- learners ------------------------------------------------------------------------------------


class Learner(Protocol):
    def choose(self, r: Round) -> tuple[int, Any]: ...
    def learn(self, token: Any, reward: float) -> None: ...


def _sample(pmf: FloatArray, rng: np.random.Generator) -> int:
    cdf = np.cumsum(pmf)
    return min(int(np.searchsorted(cdf, rng.random() * cdf[-1], side="right")), len(pmf) - 1)


class DensePolicy:
    """A ``/v1`` policy's maths: one head over ``[x, 1]``, theta at zeros."""

    def __init__(self, kind: str, k: int, d: int, seed: int) -> None:
        self.policy = SoftmaxLinearPolicy((k,), d + 1)
        self.theta = self.policy.zeros()
        self.rng = np.random.default_rng(seed)
        self.kind = kind
        if kind != "article":
            self.learner = DenseLearner(LearnerSettings(kind=kind), self.policy)  # type: ignore[arg-type]
            self.state = self.learner.new_state()
            self.floor = self.learner.min_probability
        else:
            self.floor = 0.0

    def choose(self, r: Round) -> tuple[int, Any]:
        phi = np.append(r.context, 1.0)
        pr = self.policy.distributions(self.theta, phi[None], min_probability=self.floor)[0][0]
        a = _sample(pr, self.rng)
        return a, (phi, a)

    def learn(self, token: Any, reward: float) -> None:
        phi, a = token
        actions = np.array([[a]])
        if self.kind == "article":
            grads = self.policy.gradient(self.theta, phi[None], actions)
            with contextlib.suppress(DivergenceError):  # refused by the service, as here
                self.theta = apply_update(self.theta, grads, np.array([reward]), 0.1)
        else:
            self.theta = self.learner.update(self.theta, self.state, phi[None], actions, [reward])


class RankPolicy:
    """A Personalizer loop's maths: hashed JSON features, ``z_a = theta . phi(context, a)``."""

    def __init__(self, kind: str, k: int, seed: int, bits: int = 18) -> None:
        self.featurizer = Featurizer(bits=bits)
        self.theta = np.zeros(2**bits)
        self.state = LearnerState.zeros(2**bits)
        self.settings = LearnerSettings(kind=kind if kind != "article" else "softmax_regression")  # type: ignore[arg-type]
        self.kind = kind
        self.rng = np.random.default_rng(seed)
        # the loop's old default: the article's rule at learningRate 0.5, 20% exploration
        self.floor = self.settings.epsilon / k if kind != "article" else 0.2 / k

    def _rows(self, r: Round) -> Any:
        if r.categorical is not None:
            context = HashedFeatures.of(flatten([{"user": r.categorical}]))
        else:
            context = HashedFeatures.of(
                flatten([{"x": {f"x{j}": float(v) for j, v in enumerate(r.context)}}])
            )
        assert r.action_features is not None
        actions = []
        for a, v in enumerate(r.action_features):
            body: dict[str, Any] = {"v": {f"v{j}": float(x) for j, x in enumerate(v)}}
            if r.categorical is not None:
                body = {"food": {"kind": FOODS[a][1], "calories": float(v[0])}}
            actions.append(HashedFeatures.of(flatten([body])))
        return self.featurizer.rows(context, actions, [str(a) for a in range(len(actions))])

    def choose(self, r: Round) -> tuple[int, Any]:
        rows = self._rows(r)
        z = ranking.scores(self.theta, rows)
        pr = SoftmaxLinearPolicy((len(z),), 1).distributions(
            z[None, :], np.ones((1, 1)), min_probability=self.floor
        )
        a = _sample(pr[0][0], self.rng)
        return a, (rows, a, z, pr[0][0])

    def learn(self, token: Any, reward: float) -> None:
        rows, a, _, _ = token
        if self.kind == "article":
            z = ranking.scores(self.theta, rows)
            dz = ranking.logit_gradient(z, a, "probability", min_probability=self.floor)
            indices, values = ranking.theta_gradient(rows, dz)
            np.add.at(self.theta, indices, 0.5 * reward * values)
            return
        if self.kind == "policy_gradient":
            z = ranking.scores(self.theta, rows)
            dz = ranking.logit_gradient(z, a, "log_probability", min_probability=self.floor)
            per_entry = np.repeat(dz, np.diff(rows.starts))
            sparse_policy_gradient_update(
                self.settings, self.theta, self.state, rows.indices, rows.values, per_entry, reward
            )
            return
        indices, values = rows.row(a)
        sparse_regression_update(self.settings, self.theta, self.state, indices, values, reward)


class VowpalWabbit:
    def __init__(self, arguments: str, k: int, seed: int) -> None:
        import vowpalwabbit

        self.vw = vowpalwabbit.Workspace(f"--cb_explore_adf -q :: --quiet --random_seed {seed} {arguments}")
        self.rng = np.random.default_rng(seed)
        self.k = k

    def _lines(self, r: Round) -> list[str]:
        if r.categorical is not None:
            shared = "shared |u " + " ".join(f"{k}={v}" for k, v in r.categorical.items())
        else:
            shared = "shared |s " + " ".join(f"x{j}:{v:.9g}" for j, v in enumerate(r.context) if v != 0)
        actions = []
        for a in range(self.k):
            line = f"|a id{a}"
            if r.action_features is not None:
                if r.categorical is not None:
                    line = f"|a id{a} kind={FOODS[a][1]} calories:{r.action_features[a][0]:.9g}"
                else:
                    line += " |v " + " ".join(f"v{j}:{x:.9g}" for j, x in enumerate(r.action_features[a]))
            actions.append(line)
        return [shared, *actions]

    def choose(self, r: Round) -> tuple[int, Any]:
        lines = self._lines(r)
        pmf = np.asarray(self.vw.predict(lines), dtype=np.float64)
        a = _sample(pmf, self.rng)
        return a, (lines, a, float(pmf[a] / pmf.sum()))

    def learn(self, token: Any, reward: float) -> None:
        lines, a, probability = token
        lines = list(lines)
        lines[a + 1] = f"0:{-reward}:{probability} {lines[a + 1]}"
        self.vw.learn(lines)


VW = {
    "vw epsilon": "",
    "vw personalizer": "--epsilon 0.2 --power_t 0 -l 0.001 --cb_type mtr",
    "vw softmax": "--softmax --lambda 10",
    "vw squarecb": "--squarecb",
    "vw regcb": "--regcb",
    "vw bag": "--bag 5",
    "vw cover": "--cover 5",
}
OURS = ("softmax_regression", "policy_gradient", "article")
DEFAULT = "softmax_regression"
LEARNERS = (*OURS, *VW)


def make(name: str, stream: Stream, seed: int) -> Learner:
    if name in VW:
        return VowpalWabbit(VW[name], stream.n_actions, seed)
    if stream.rounds[0].action_features is not None:
        return RankPolicy(name, stream.n_actions, seed)
    return DensePolicy(name, stream.n_actions, stream.rounds[0].context.shape[0], seed)


def play(learner: Learner, stream: Stream) -> float:
    """The progressive mean reward: every reward counted when it arrives (delayed ones included)."""
    pending: list[tuple[int, Any, float]] = []
    total = 0.0
    for t, r in enumerate(stream.rounds):
        a, token = learner.choose(r)
        pending.append((t + r.delay, token, float(r.rewards[a])))
        due = [p for p in pending if p[0] <= t]
        pending = [p for p in pending if p[0] > t]
        for _, tok, reward in sorted(due, key=lambda p: p[0]):
            learner.learn(tok, reward)
            total += reward
    for _, tok, reward in pending:
        learner.learn(tok, reward)
        total += reward
    return total / len(stream.rounds)


def run(task: tuple[str, str, int]) -> tuple[str, str, int, float, float]:
    stream_name, learner_name, seed = task
    stream = STREAMS[stream_name](seed)
    start = time.perf_counter()
    figure = play(make(learner_name, stream, seed), stream)
    return stream_name, learner_name, seed, figure, time.perf_counter() - start


def paired_p(a: Sequence[float], b: Sequence[float]) -> float:
    """Two-sided p of the paired t-test (1 when the differences are all equal)."""
    from scipy import stats

    diff = np.asarray(a) - np.asarray(b)
    if diff.shape[0] < 2:
        return 1.0
    if np.allclose(diff, diff[0]):
        return 0.0 if diff[0] != 0 else 1.0
    return float(stats.ttest_rel(a, b).pvalue)


def report(results: dict[tuple[str, str], dict[int, float]], streams: Sequence[str],
           learners: Sequence[str]) -> Iterator[str]:  # fmt: skip
    width = max(len(n) for n in learners) + 2
    yield "progressive mean reward, mean (sd) over seeds"
    yield "stream".ljust(15) + "".join(n.rjust(width + 6) for n in learners)
    ranks: dict[str, list[float]] = {n: [] for n in learners}
    for s in streams:
        means = {n: float(np.mean(list(results[s, n].values()))) for n in learners}
        line = s.ljust(15)
        for n in learners:
            values = list(results[s, n].values())
            line += f"{means[n]:.3f} ({np.std(values):.3f})".rjust(width + 6)
        yield line
        order = sorted(learners, key=lambda n: -means[n])
        for n in learners:  # ties share their mean rank
            tied = [i + 1 for i, m in enumerate(order) if means[m] == means[n]]
            ranks[n].append(float(np.mean(tied)))
    yield "mean".ljust(15) + "".join(
        f"{np.mean([np.mean(list(results[s, n].values())) for s in streams]):.3f}".rjust(width + 6)
        for n in learners
    )
    yield "mean rank".ljust(15) + "".join(f"{np.mean(ranks[n]):.2f}".rjust(width + 6) for n in learners)
    if DEFAULT in learners:
        yield ""
        yield f"{DEFAULT} against each (streams won / lost at p < 0.05, paired t-test over seeds)"
        for n in learners:
            if n == DEFAULT:
                continue
            wins = losses = 0
            for s in streams:
                seeds = sorted(results[s, DEFAULT])
                a = [results[s, DEFAULT][i] for i in seeds]
                b = [results[s, n][i] for i in seeds]
                if paired_p(a, b) < 0.05:
                    wins += np.mean(a) > np.mean(b)
                    losses += np.mean(a) < np.mean(b)
            yield f"  vs {n:<20} {wins} won, {losses} lost, {len(streams) - wins - losses} even"


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--streams", default=",".join(STREAMS))
    parser.add_argument("--learners", default=",".join(LEARNERS))
    parser.add_argument("--json", type=Path)
    parser.add_argument(
        "--merge",
        type=Path,
        help="a previous run's --json: its figures, replaced by this run's where both have one",
    )
    args = parser.parse_args(argv)
    streams = args.streams.split(",")
    learners = args.learners.split(",")
    tasks = [(s, n, seed) for s in streams for seed in range(args.seeds) for n in learners]
    results: dict[tuple[str, str], dict[int, float]] = {(s, n): {} for s in streams for n in learners}
    if args.merge:
        rows = json.loads(args.merge.read_text())
        for row in rows:
            results.setdefault((row["stream"], row["learner"]), {})[row["seed"]] = row["mean_reward"]
        streams = list(dict.fromkeys([*(row["stream"] for row in rows), *streams]))
        learners = list(dict.fromkeys([*(row["learner"] for row in rows), *learners]))
    seconds: dict[str, float] = {n: 0.0 for n in learners}
    with ProcessPoolExecutor(args.jobs) as pool:
        for s, n, seed, figure, took in pool.map(run, tasks, chunksize=1):
            results[s, n][seed] = figure
            seconds[n] += took
    for line in report(results, streams, learners):
        print(line)
    print("\nseconds per learner (all runs): " + ", ".join(f"{n} {t:.0f}" for n, t in seconds.items()))
    if args.json:
        args.json.write_text(json.dumps([
            {"stream": s, "learner": n, "seed": seed, "mean_reward": v}
            for (s, n), by_seed in results.items() for seed, v in by_seed.items()
        ], indent=1))  # fmt: skip


if __name__ == "__main__":
    main()
