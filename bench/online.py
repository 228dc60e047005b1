"""Online learning benchmark: a synthetic contextual bandit, the service's online rules against
Vowpal Wabbit's contextual-bandit explorers, on the same stream in the same order.

The stream
----------
``--seed`` (default 0) draws a hidden model and a stream of ``--rounds`` (default 20,000) rounds:
10 actions, 20 features. The hidden model is a linear score per action, ``s_a(x) = w_a . x + c_a``
(``w_a ~ N(0, I / 20)``, ``c_a ~ N(0, 0.25)``), and action ``a`` pays 1 with probability
``p_a(x) = sigmoid(4 s_a(x) - 3)``, else 0. Each round has a context ``x_t ~ N(0, I)`` and one
uniform draw ``u_t``; whichever learner takes action ``a`` in round ``t`` gets ``1 if u_t < p_a(x_t)``
(common random numbers: two learners that take the same action get the same reward). The figures
printed with the stream: uniform random's expected mean reward, the best single action's, and the
oracle's (the best action of each context), which no learner can beat in expectation.

The learners, one decision and then its reward each round (the online loop)
---------------------------------------------------------------------------
* ``uniform``: uniform random.
* the service's rules, through the service's own code: a ``LivePolicy``
  (service/policies/domain.py) built directly, as a policy row would give it, and driven by
  ``LivePolicy.decide`` and ``LivePolicy.apply_rewards``, exactly as a decision and its reward
  are: one head of 10 actions over the 20 features plus a bias (``feature_map: identity``,
  ``bias: true``), theta starting at zeros (``init: zeros``), analytic gradient:

  - ``article rule``: ``objective: probability``, no baseline;
  - ``+ baseline``: ``probability`` with ``baseline: {"kind": "running_mean", "rate": 0.01}``;
  - ``log_probability + baseline``: the same baseline;
  - each of them also ``+ floor``: ``min_probability: 0.005`` (``eps = K m = 0.05``, the mixing of
    VW's default epsilon-greedy);
  - ``reward model, natural step``: ``reward_model: {"kind": "linear", "rate": 0.3, "step":
    "natural"}`` (service/rl/reward_model.py), no baseline;
  - ``reward model, doubly robust (log_probability)``: the same model with ``"step":
    "doubly_robust"`` and ``objective: log_probability``.

* Vowpal Wabbit (``--cb_explore_adf``, one shared namespace ``s`` with the 20 features, one action
  namespace ``a`` with an indicator per action, ``-q sa``: a linear model of the cost per action,
  the model class of ours), with its explorers ``--epsilon 0.05`` (its default), ``--softmax
  --lambda 30`` and ``--bag 5``. VW gives a distribution; this script samples it (with its own
  seeded generator) and VW learns from the logged ``0:cost:probability`` of the chosen action,
  ``cost = -reward``. (``--lambda``: 30 beat 3 and came level with 10 in a preliminary sweep on this
  stream, a tuning ours did not get.)

Tuning: each configuration (ours and VW's) runs a grid of 5 learning rates, a factor of 3 apart,
and its best final figure is reported; the grid and every result of it are printed. The grids:
``probability`` 0.3-30, ``log_probability`` (doubly robust included) 0.03-3 (its gradient lacks
the ``pr_a`` factor), the natural step 0.003-0.3 (its step has no ``pr`` factor at all, and
``phi^T dz`` moves a state's logits by about ``|phi|^2 = 21`` times ``dz``), VW's ``-l`` 0.3-30.
The reward model's own rate is its default, 0.3, not swept here (see docs/benchmarks.md).
Then the best configuration of ours and the best of VW's run again with
``--repeats`` sampling seeds on the same stream, for the noise of one run (sd) and of the mean.

``--http``: the best configuration of ours also runs over HTTP against a real service (``pgs
serve`` started by this script on a free port of 127.0.0.1 with a temporary SQLite file, in
/dev/shm where there is one, stopped by its PID), one ``POST /v1/policies/{id}/decisions`` and one
``POST /v1/decisions/{id}/reward`` per round through one keep-alive connection, on the same stream
in the same order. The service
samples with its own generator, so its figure is compared with the in-process runs' mean in units
of their sd (the noise of a single run): within 3 sd is "the same figure within noise".
``--http-all``: every configuration of ours at its best learning rate over HTTP (much longer).

What it prints: the progressive mean reward (the mean of all rewards received so far) at a few
checkpoints and at the end, per configuration at its best learning rate, then the grid, the
repeats and the HTTP check. ``--json FILE`` also writes them as JSON to FILE.

How to run
----------
Vowpal Wabbit is in the optional extra ``bench`` (``pip install -e '.[bench]'``, or ``pip install
'vowpalwabbit>=9'``)::

    PYTHONPATH=$PWD .venv/bin/python bench/online.py [--http] [--jobs 2] [--rounds 20000]

``--jobs N`` runs the grid in N processes (default 2). On 2 shared cores the in-process part takes
about 3-5 minutes, and ``--http`` about 2 minutes more (20,000 rounds, 40,000 requests).
"""

from __future__ import annotations

import sys
from pathlib import Path

# Run as a script, this file's folder comes first on sys.path, and its http.py would shadow the
# standard library's `http` package (which httpx imports): put the repository there instead.
if sys.path and Path(sys.path[0] or ".").resolve() == Path(__file__).resolve().parent:
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import argparse
import contextlib
import json
import math
import os
import shutil
import statistics
import tempfile
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from functools import lru_cache
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from service.policies.domain import LivePolicy

ACTIONS = 10
FEATURES = 20
REWARD_GAIN, REWARD_OFFSET = 4.0, 3.0
"""p_a(x) = sigmoid(GAIN * s_a(x) - OFFSET): uniform earns about 0.23, the oracle about 0.86."""
BASELINE_RATE = 0.01
FLOOR = 0.005
"""min_probability: eps = ACTIONS * FLOOR = 0.05, VW's default epsilon."""
PROBABILITY_RATES = (0.3, 1.0, 3.0, 10.0, 30.0)
LOG_PROBABILITY_RATES = (0.03, 0.1, 0.3, 1.0, 3.0)
NATURAL_RATES = (0.003, 0.01, 0.03, 0.1, 0.3)
REWARD_MODEL_RATE = 0.3
"""The reward model's NLMS rate (its default)."""
VW_RATES = (0.3, 1.0, 3.0, 10.0, 30.0)
VW_EXPLORERS = {"epsilon-greedy": "--epsilon 0.05", "softmax": "--softmax --lambda 30", "bagging": "--bag 5"}
CHECKPOINTS = (1_000, 5_000, 10_000)
NOISE_SDS = 3.0
"""The HTTP figure is "the same within noise" if within this many sds of one in-process run."""

FloatArray = NDArray[np.float64]


# --------------------------------------------------------------------------------------------------
# The stream


@dataclass(frozen=True)
class Stream:
    contexts: FloatArray  # (T, FEATURES)
    pay: FloatArray  # (T, ACTIONS): the probability that each action pays 1
    draws: FloatArray  # (T,): the round's uniform draw; action a pays 1 if draw < pay[t, a]

    @property
    def rounds(self) -> int:
        return int(self.contexts.shape[0])

    def reward(self, t: int, action: int) -> float:
        return 1.0 if self.draws[t] < self.pay[t, action] else 0.0

    def summary(self) -> dict[str, float]:
        return {
            "uniform": float(self.pay.mean()),
            "best_single_action": float(self.pay.mean(axis=0).max()),
            "oracle": float(self.pay.max(axis=1).mean()),
        }


@lru_cache(maxsize=2)
def make_stream(seed: int, rounds: int) -> Stream:
    rng = np.random.default_rng(seed)
    weights = rng.normal(size=(ACTIONS, FEATURES)) / math.sqrt(FEATURES)
    offsets = rng.normal(scale=0.5, size=ACTIONS)
    contexts = rng.normal(size=(rounds, FEATURES))
    scores = contexts @ weights.T + offsets
    pay = 1.0 / (1.0 + np.exp(-(REWARD_GAIN * scores - REWARD_OFFSET)))
    return Stream(contexts, pay, rng.random(rounds))


# --------------------------------------------------------------------------------------------------
# Configurations


@dataclass(frozen=True)
class Config:
    """One learner with its settings; `learning_rate` is the grid's variable."""

    name: str
    kind: str  # "uniform", "service" or "vw"
    learning_rate: float = 0.0
    objective: str = "probability"
    baseline: bool = False
    min_probability: float = 0.0
    explorer: str = ""  # VW's explorer arguments
    reward_model: str = ""  # the reward model's step ("natural", "doubly_robust"); "": none

    def policy_body(self) -> dict[str, Any]:
        """The `POST /v1/policies` body of a service configuration."""
        return {
            "name": f"bench-online {self.name}",
            "features": FEATURES,
            "heads": [{"name": "action", "actions": [f"a{i}" for i in range(ACTIONS)]}],
            "feature_map": "identity",
            "bias": True,
            "init": {"distribution": "zeros"},
            "learning_rate": self.learning_rate,
            "objective": self.objective,
            "derivative": "analytic",
            "baseline": {"kind": "running_mean" if self.baseline else "none", "rate": BASELINE_RATE},
            "min_probability": self.min_probability,
            "reward_model": {
                "kind": "linear" if self.reward_model else "none",
                "rate": REWARD_MODEL_RATE,
                "step": self.reward_model or "natural",
            },
        }


def service_configs() -> list[tuple[Config, tuple[float, ...]]]:
    rules = [
        ("article rule", "probability", False),
        ("+ baseline", "probability", True),
        ("log_probability + baseline", "log_probability", True),
    ]
    out: list[tuple[Config, tuple[float, ...]]] = []
    for floor in (0.0, FLOOR):
        for name, objective, baseline in rules:
            config = Config(
                name + (" + floor" if floor else ""), "service", objective=objective, baseline=baseline,
                min_probability=floor,
            )  # fmt: skip
            out.append((config, PROBABILITY_RATES if objective == "probability" else LOG_PROBABILITY_RATES))
    models = [
        ("reward model, natural step", "natural", NATURAL_RATES),
        ("reward model, doubly robust (log_probability)", "doubly_robust", LOG_PROBABILITY_RATES),
    ]
    for name, step, rates in models:
        config = Config(name, "service", objective="log_probability", reward_model=step)
        out.append((config, rates))
    return out


def vw_configs() -> list[tuple[Config, tuple[float, ...]]]:
    return [(Config(f"VW {name}", "vw", explorer=args), VW_RATES) for name, args in VW_EXPLORERS.items()]


# --------------------------------------------------------------------------------------------------
# Learners: choose an action for a context, then learn from its reward


class Learner(Protocol):
    def choose(self, context: list[float]) -> int: ...
    def learn(self, reward: float) -> None: ...
    def close(self) -> None: ...


class Uniform:
    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def choose(self, context: list[float]) -> int:
        return int(self.rng.integers(ACTIONS))

    def learn(self, reward: float) -> None:
        pass

    def close(self) -> None:
        pass


class InProcess:
    """The service's maths: a LivePolicy as a stored row of `config.policy_body()` would load."""

    def __init__(self, config: Config, seed: int) -> None:
        body = config.policy_body()
        self.policy = LivePolicy(
            id="bench", version=1, state_size=FEATURES, feature_map="identity", bias=True,
            n_features=FEATURES + 1, heads=body["heads"], learning_rate=config.learning_rate,
            objective=body["objective"], derivative="analytic", theta=np.zeros((FEATURES + 1, ACTIONS)),
            baseline_kind=body["baseline"]["kind"], baseline_rate=BASELINE_RATE,
            min_probability=config.min_probability, reward_model_kind=body["reward_model"]["kind"],
            reward_model_rate=REWARD_MODEL_RATE, reward_model_step=body["reward_model"]["step"],
        )  # fmt: skip
        self.rng = np.random.default_rng(seed)
        self.pending: tuple[list[float], int] | None = None

    def choose(self, context: list[float]) -> int:
        ok, _, actions, _ = self.policy.decide([context], [False], self.rng)
        if not ok[0]:
            raise RuntimeError("the policy's logits are not finite")
        self.pending = (context, actions[0][0])
        return actions[0][0]

    def learn(self, reward: float) -> None:
        assert self.pending is not None
        context, action = self.pending
        self.policy.apply_rewards([context], [[action]], [reward])

    def close(self) -> None:
        pass


class VowpalWabbit:
    """VW's `--cb_explore_adf`: it gives the distribution, we sample it and log the probability."""

    ACTION_LINES = tuple(f"|a id{i}" for i in range(ACTIONS))

    def __init__(self, config: Config, seed: int) -> None:
        import vowpalwabbit

        self.vw = vowpalwabbit.Workspace(
            f"--cb_explore_adf -q sa --quiet -l {config.learning_rate} {config.explorer} --random_seed {seed}"
        )
        self.rng = np.random.default_rng(seed)
        self.pending: tuple[str, int, float] | None = None

    def choose(self, context: list[float]) -> int:
        shared = "shared |s " + " ".join(f"x{j}:{v:.6g}" for j, v in enumerate(context))
        pmf = np.asarray(self.vw.predict([shared, *self.ACTION_LINES]), dtype=np.float64)
        cdf = np.cumsum(pmf)
        action = min(int(np.searchsorted(cdf, self.rng.random() * cdf[-1], side="right")), ACTIONS - 1)
        self.pending = (shared, action, float(pmf[action]))
        return action

    def learn(self, reward: float) -> None:
        assert self.pending is not None
        shared, action, probability = self.pending
        lines = [shared, *self.ACTION_LINES]
        lines[action + 1] = f"0:{-reward}:{probability} {self.ACTION_LINES[action]}"
        self.vw.learn(lines)

    def close(self) -> None:
        self.vw.finish()


class OverHttp:
    """A policy of the running service, one decision and one reward per round."""

    def __init__(self, base: str, config: Config) -> None:
        import httpx

        self.client = httpx.Client(base_url=base, timeout=60.0)
        created = self.client.post("/v1/policies", json=config.policy_body())
        created.raise_for_status()
        self.policy_id: str = created.json()["id"]
        self.decision_id: str | None = None

    def choose(self, context: list[float]) -> int:
        r = self.client.post(f"/v1/policies/{self.policy_id}/decisions", json={"state": context})
        r.raise_for_status()
        body = r.json()
        self.decision_id = body["id"]
        index: int = body["heads"][0]["index"]
        return index

    def learn(self, reward: float) -> None:
        self.client.post(
            f"/v1/decisions/{self.decision_id}/reward", json={"reward": reward}
        ).raise_for_status()

    def close(self) -> None:
        self.client.close()


# --------------------------------------------------------------------------------------------------
# Runs


@dataclass(frozen=True)
class Run:
    config: Config
    seed: int
    means: dict[int, float]  # progressive mean reward at each checkpoint (and the last round)
    seconds: float

    @property
    def final(self) -> float:
        return self.means[max(self.means)]


def checkpoints(rounds: int) -> list[int]:
    return [c for c in CHECKPOINTS if c < rounds] + [rounds]


def play(learner: Learner, stream: Stream) -> dict[int, float]:
    """The online loop: each round one decision, then its reward."""
    marks, total, means = set(checkpoints(stream.rounds)), 0.0, {}
    contexts = stream.contexts.tolist()
    for t, context in enumerate(contexts):
        reward = stream.reward(t, learner.choose(context))
        learner.learn(reward)
        total += reward
        if t + 1 in marks:
            means[t + 1] = total / (t + 1)
    return means


def make_learner(config: Config, seed: int) -> Learner:
    if config.kind == "uniform":
        return Uniform(seed)
    if config.kind == "service":
        return InProcess(config, seed)
    return VowpalWabbit(config, seed)


def run(task: tuple[Config, int, int, int]) -> Run:
    """One configuration on the stream (in a worker process of the pool)."""
    config, seed, stream_seed, rounds = task
    stream = make_stream(stream_seed, rounds)
    learner = make_learner(config, seed)
    started = time.perf_counter()
    try:
        means = play(learner, stream)
    finally:
        learner.close()
    return Run(config, seed, means, time.perf_counter() - started)


def run_all(tasks: Sequence[tuple[Config, int, int, int]], jobs: int) -> list[Run]:
    if jobs <= 1:
        return [run(task) for task in tasks]
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        return list(pool.map(run, tasks))


@dataclass(frozen=True)
class Noise:
    mean: float
    sd: float
    finals: list[float]

    @property
    def se(self) -> float:
        return self.sd / math.sqrt(len(self.finals))


def noise_of(runs: Sequence[Run]) -> Noise:
    finals = [r.final for r in runs]
    return Noise(statistics.fmean(finals), statistics.stdev(finals) if len(finals) > 1 else 0.0, finals)


# --------------------------------------------------------------------------------------------------
# The service over HTTP


@dataclass(frozen=True)
class HttpRun:
    name: str
    learning_rate: float
    means: dict[int, float]
    seconds: float
    in_process: Noise | None  # the in-process runs of the same configuration, for the comparison

    @property
    def final(self) -> float:
        return self.means[max(self.means)]

    @property
    def sds_off(self) -> float | None:
        if self.in_process is None or self.in_process.sd == 0.0:
            return None
        return (self.final - self.in_process.mean) / self.in_process.sd


@dataclass
class RunningService:
    base: str
    workdir: Path


@contextlib.contextmanager
def running_service() -> Iterator[RunningService]:
    """`pgs serve` on a free port with a temporary SQLite file, stopped by its PID afterwards."""
    from bench.harness import Server, free_port

    # The figure is a mean reward, not a speed: a database in memory (/dev/shm) only saves time.
    shm = Path("/dev/shm")
    workdir = Path(tempfile.mkdtemp(prefix="pgs-bench-online-", dir=shm if shm.is_dir() else None))
    env = {**os.environ, "PGS_DATABASE_URL": f"sqlite:///{workdir / 'pgs.db'}", "PGS_LOG_LEVEL": "warning"}
    port = free_port()
    argv = [sys.executable, "-m", "service.cli", "serve", "--port", str(port)]
    server = Server("service", argv, env, port, workdir)
    try:
        log(f"service pid {server.pid} on {server.base} (sqlite in {workdir})")
        server.wait_ready()
        yield RunningService(server.base, workdir)
    finally:
        server.stop()
        shutil.rmtree(workdir, ignore_errors=True)


def run_http(base: str, config: Config, stream: Stream, in_process: Noise | None) -> HttpRun:
    learner = OverHttp(base, config)
    started = time.perf_counter()
    try:
        means = play(learner, stream)
    finally:
        learner.close()
    return HttpRun(config.name, config.learning_rate, means, time.perf_counter() - started, in_process)


# --------------------------------------------------------------------------------------------------
# Report


def log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def best_of(grid: dict[str, list[Run]]) -> dict[str, Run]:
    return {name: max(runs, key=lambda r: r.final) for name, runs in grid.items()}


def table(rows: Sequence[tuple[str, str, str, Run]], marks: list[int]) -> list[str]:
    head = "| configuration | grid (learning rate) | best | " + " | ".join(f"{m:,}" for m in marks) + " |"
    lines = [head, "| --- | --- | --- |" + " --- |" * len(marks)]
    for name, grid, best, r in rows:
        cells = " | ".join(f"{r.means[m]:.3f}" for m in marks)
        lines.append(f"| {name} | {grid} | {best} | {cells} |")
    return lines


def rates_text(rates: Sequence[float]) -> str:
    return ", ".join(f"{x:g}" for x in rates)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--seed", type=int, default=0, help="the stream's seed (hidden model and rounds)")
    parser.add_argument("--rounds", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=5, help="sampling seeds of the two best (default 5)")
    parser.add_argument("--jobs", type=int, default=2, help="processes for the in-process runs (default 2)")
    parser.add_argument(
        "--http", action="store_true", help="also run the best service configuration over HTTP"
    )
    parser.add_argument(
        "--http-all", action="store_true", help="run every service configuration (best rate) over HTTP"
    )
    parser.add_argument("--json", type=Path, metavar="FILE", help="also write the results as JSON to FILE")
    args = parser.parse_args(argv)
    if args.rounds < 1 or args.repeats < 1 or args.jobs < 1:
        parser.error("--rounds, --repeats and --jobs must be positive")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    stream = make_stream(args.seed, args.rounds)
    marks = checkpoints(args.rounds)
    summary = stream.summary()
    log(
        f"stream: seed {args.seed}, {args.rounds:,} rounds, {ACTIONS} actions, {FEATURES} features; "
        f"expected mean reward of uniform {summary['uniform']:.3f}, best single action "
        f"{summary['best_single_action']:.3f}, oracle {summary['oracle']:.3f}"
    )
    methods = service_configs() + vw_configs()
    seed = args.seed + 1
    tasks = [(Config("uniform", "uniform"), seed, args.seed, args.rounds)]
    tasks += [
        (replace(c, learning_rate=lr), seed, args.seed, args.rounds) for c, rates in methods for lr in rates
    ]
    log(f"grid: {len(tasks)} runs in {args.jobs} process(es) ...")
    started = time.perf_counter()
    runs = run_all(tasks, args.jobs)
    log(f"grid done in {time.perf_counter() - started:.0f} s")
    uniform, grid_runs = runs[0], runs[1:]
    grid: dict[str, list[Run]] = {}
    for r in grid_runs:
        grid.setdefault(r.config.name, []).append(r)
    best = best_of(grid)
    ours = max((best[c.name] for c, _ in service_configs()), key=lambda r: r.final)
    theirs = max((best[c.name] for c, _ in vw_configs()), key=lambda r: r.final)

    repeat_seeds = [seed + i for i in range(args.repeats)]
    log(f"repeats: the best of ours ({ours.config.name}) and of VW ({theirs.config.name}), "
        f"{args.repeats} sampling seeds each ...")  # fmt: skip
    repeats = run_all(
        [(r.config, s, args.seed, args.rounds) for r in (ours, theirs) for s in repeat_seeds], args.jobs
    )
    ours_noise = noise_of(repeats[: args.repeats])
    theirs_noise = noise_of(repeats[args.repeats :])

    http_runs: list[HttpRun] = []
    if args.http or args.http_all:
        configs = [best[c.name].config for c, _ in service_configs()] if args.http_all else [ours.config]
        with running_service() as service:
            for config in configs:
                log(f"over HTTP: {config.name}, learning rate {config.learning_rate:g} ...")
                noise = ours_noise if config == ours.config else None
                http_runs.append(run_http(service.base, config, stream, noise))
                log(f"  {http_runs[-1].final:.4f} in {http_runs[-1].seconds:.0f} s")

    rates = {c.name: rates for c, rates in methods}
    rows = [("uniform random", "-", "-", uniform)]
    rows += [(name, rates_text(rates[name]), f"{r.config.learning_rate:g}", r) for name, r in best.items()]
    result = {
        "stream": {"seed": args.seed, "rounds": args.rounds, "actions": ACTIONS, "features": FEATURES,
                   **summary},
        "settings": {"baseline_rate": BASELINE_RATE, "min_probability": FLOOR, "vw_explorers": VW_EXPLORERS},
        "best": [{"name": n, "grid": g, "learning_rate": b, "means": r.means, "seconds": r.seconds}
                 for n, g, b, r in rows],
        "grid": {name: {f"{r.config.learning_rate:g}": r.final for r in rs} for name, rs in grid.items()},
        "repeats": {ours.config.name: asdict(ours_noise), theirs.config.name: asdict(theirs_noise)},
        "http": [asdict(h) | {"sds_off": h.sds_off} for h in http_runs],
        "machine": {"cpus": os.cpu_count(), "python": sys.version.split()[0]},
    }  # fmt: skip
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    print(f"\nprogressive mean reward, seed {args.seed} ({args.rounds:,} rounds); expected: uniform "
          f"{summary['uniform']:.3f}, best single action {summary['best_single_action']:.3f}, oracle "
          f"{summary['oracle']:.3f}\n")  # fmt: skip
    print("\n".join(table(rows, marks)))
    print("\nthe grid (final progressive mean reward per learning rate):")
    for name, rs in grid.items():
        print(f"  {name:<34} " + "  ".join(f"{r.config.learning_rate:g}: {r.final:.3f}" for r in rs))
    print(f"\n{args.repeats} sampling seeds on the same stream (mean, sd of one run, se of the mean):")
    for r, n in ((ours, ours_noise), (theirs, theirs_noise)):
        print(f"  {r.config.name} (learning rate {r.config.learning_rate:g}): {n.mean:.4f}, sd {n.sd:.4f}, "
              f"se {n.se:.4f}  [{', '.join(f'{x:.4f}' for x in n.finals)}]")  # fmt: skip
    gap, se = ours_noise.mean - theirs_noise.mean, math.hypot(ours_noise.se, theirs_noise.se)
    verdict = "matches or beats" if gap >= -2 * se else "is BELOW"
    print(f"  ours - VW: {gap:+.4f} (se {se:.4f}): the service's best {verdict} VW's best explorer")
    for h in http_runs:
        line = (
            f"\nover HTTP: {h.name} (learning rate {h.learning_rate:g}): {h.final:.4f} in {h.seconds:.0f} s"
        )
        if h.sds_off is not None and h.in_process is not None:
            same = "the same within noise" if abs(h.sds_off) <= NOISE_SDS else "NOT the same"
            mean, sd = h.in_process.mean, h.in_process.sd
            line += f"; in process {mean:.4f} (sd {sd:.4f}): {h.sds_off:+.1f} sd, {same}"
        print(line + "  checkpoints " + ", ".join(f"{m:,}: {v:.3f}" for m, v in h.means.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
