"""The jobs API without workers: creation, limits, listing, cancelling a queued job, rollouts."""

from __future__ import annotations

from fastapi.testclient import TestClient

from service.rl.reinforce import Trainer, TrainingConfig


def test_post_job_gives_202_location_and_a_policy_that_refuses_rewards_and_deletion(
    client: TestClient,
) -> None:
    r = client.post("/v1/jobs", json={"environment": "puck_world", "epochs": 50, "seed": 3})
    assert r.status_code == 202
    job = r.json()
    assert r.headers["Location"] == f"/v1/jobs/{job['id']}"
    assert job["status"] == "queued" and job["attempts"] == 0 and job["max_attempts"] == 3
    assert job["progress"] == {"epoch": 0, "epochs": 50}
    assert client.get(f"/v1/jobs/{job['id']}").json()["id"] == job["id"]
    policy = job["policy_id"]
    # the job's policy serves decisions with the training's initial theta ...
    theta = client.get(f"/v1/policies/{policy}/theta").json()["theta"]
    assert theta == Trainer(TrainingConfig(epochs=0), seed=3).theta.tolist()
    d = client.post(f"/v1/policies/{policy}/decisions", json={"state": [10, 20, 250, 250]})
    assert d.status_code == 201
    # ... but takes no reward and cannot be deleted while the job owns it
    assert client.post(f"/v1/decisions/{d.json()['id']}/reward", json={"reward": 1}).status_code == 409
    assert client.delete(f"/v1/policies/{policy}").status_code == 409


def test_hello_world_job_policy_starts_from_the_seeds_theta(client: TestClient) -> None:
    job = client.post("/v1/jobs", json={"environment": "hello_world", "epochs": 5, "seed": 11}).json()
    theta = client.get(f"/v1/policies/{job['policy_id']}/theta").json()["theta"]
    assert theta == Trainer(TrainingConfig(environment="hello_world", epochs=0), seed=11).theta.tolist()
    assert job["config"]["learning_rate"] is None and job["seed"] == 11


def test_absurd_or_unknown_job_options_get_4xx_problems_and_create_nothing(client: TestClient) -> None:
    bad = [
        {"environment": "puck_world", "epochs": 0},
        {"environment": "puck_world", "epochs": 10_000_000},
        {"environment": "puck_world", "epochs": 10, "trajectories_per_update": 100_000},
        {"environment": "puck_world", "epochs": 10, "max_steps": 10_000_000},
        {"environment": "puck_world", "epochs": 10, "learning_rate": -1},
        {"environment": "mars", "epochs": 10},
        {"environment": "puck_world", "epochs": 10, "surprise": 1},
    ]
    for body in bad:
        r = client.post("/v1/jobs", json=body)
        assert r.status_code == 422, (body, r.text)
        assert r.headers["content-type"] == "application/problem+json"
    r = client.post("/v1/jobs", json={"environment": "puck_world", "epochs": 10, "from_policy": "nope"})
    assert r.status_code == 404
    hello = client.post("/v1/policies", json={"template": "hello_world"}).json()
    r = client.post("/v1/jobs", json={"environment": "puck_world", "epochs": 10, "from_policy": hello["id"]})
    assert r.status_code == 422 and "does not fit puck_world" in r.json()["detail"]
    assert client.get("/v1/jobs").json()["total"] == 0


def test_from_policy_copies_the_source_theta(client: TestClient) -> None:
    source = client.post("/v1/policies", json={"template": "puck_world", "init": {"seed": 4}}).json()
    theta = client.get(f"/v1/policies/{source['id']}/theta").json()["theta"]
    job = client.post(
        "/v1/jobs", json={"environment": "puck_world", "epochs": 10, "from_policy": source["id"]}
    ).json()
    assert job["from_policy"] == source["id"]
    assert client.get(f"/v1/policies/{job['policy_id']}/theta").json()["theta"] == theta


def test_cancelling_a_queued_job_is_immediate_and_gives_the_policy_back(client: TestClient) -> None:
    job = client.post("/v1/jobs", json={"environment": "hello_world", "epochs": 5}).json()
    r = client.post(f"/v1/jobs/{job['id']}/cancel")
    assert r.status_code == 200 and r.json()["status"] == "cancelled"
    assert client.post(f"/v1/jobs/{job['id']}/cancel").json()["status"] == "cancelled"  # idempotent
    assert client.delete(f"/v1/policies/{job['policy_id']}").status_code == 204
    assert client.get(f"/v1/jobs/{job['id']}").status_code == 404  # deleted with its policy
    assert client.post("/v1/jobs/unknown/cancel").status_code == 404


def test_list_jobs_filters_by_status_and_paginates_newest_first(client: TestClient) -> None:
    ids = [
        client.post("/v1/jobs", json={"environment": "hello_world", "epochs": 3}).json()["id"]
        for _ in range(5)
    ]
    client.post(f"/v1/jobs/{ids[0]}/cancel")
    page = client.get("/v1/jobs", params={"limit": 2}).json()
    assert page["total"] == 5 and [j["id"] for j in page["items"]] == ids[::-1][:2]
    queued = client.get("/v1/jobs", params={"status": "queued", "limit": 10}).json()
    assert queued["total"] == 4 and ids[0] not in [j["id"] for j in queued["items"]]
    assert client.get("/v1/jobs", params={"status": "cancelled"}).json()["items"][0]["id"] == ids[0]
    assert client.get("/v1/jobs", params={"status": "lost"}).status_code == 422


def test_history_of_a_queued_job_is_empty_in_json_and_csv(client: TestClient) -> None:
    job = client.post("/v1/jobs", json={"environment": "hello_world", "epochs": 3}).json()
    assert client.get(f"/v1/jobs/{job['id']}/history").json()["points"] == []
    r = client.get(f"/v1/jobs/{job['id']}/history", headers={"Accept": "text/csv"})
    assert r.headers["content-type"].startswith("text/csv") and r.text == "epoch,return,steps,reached\n"
    assert client.get("/v1/jobs/nope/history").status_code == 404


def test_a_history_since_an_epoch_beyond_any_is_a_422_not_a_500(client: TestClient) -> None:
    """Found by the stateful fuzz: `since` above 2**63 overflowed SQLite's INTEGER (500)."""
    job = client.post("/v1/jobs", json={"environment": "hello_world", "epochs": 5}).json()
    for since in (2**31, 2**63, 3061774744568978595717547294720):
        r = client.get(f"/v1/jobs/{job['id']}/history", params={"since": since})
        assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json", since
    top = client.get(f"/v1/jobs/{job['id']}/history", params={"since": 2**31 - 1})
    assert top.status_code == 200 and top.json()["points"] == []


def test_rollout_runs_the_policy_once_and_is_reproducible_by_seed(client: TestClient) -> None:
    policy = client.post("/v1/policies", json={"template": "puck_world"}).json()
    r = client.get(f"/v1/policies/{policy['id']}/rollout", params={"seed": 5})
    assert r.status_code == 200
    out = r.json()
    assert out["seed"] == 5 and len(out["states"]) == out["steps"] + 1 == len(out["actions"]) + 1
    assert len(out["rewards"]) == out["steps"] and isinstance(out["reached"], bool)
    assert abs(sum(out["rewards"]) - out["return"]) < 1e-9
    assert client.get(f"/v1/policies/{policy['id']}/rollout", params={"seed": 5}).json() == out
    hello = client.post("/v1/policies", json={"template": "hello_world"}).json()
    assert client.get(f"/v1/policies/{hello['id']}/rollout").status_code == 422
    assert client.get("/v1/policies/nope/rollout").status_code == 404


def test_a_jobs_config_is_served_in_the_flat_form_it_always_had(client: TestClient) -> None:
    body = {"environment": "puck_world", "epochs": 5, "seed": 2, "max_steps": 40, "gamma": 0.5}
    job = client.post("/v1/jobs", json=body).json()
    assert job["config"] == {
        "environment": "puck_world", "epochs": 5, "learning_rate": None, "objective": "probability",
        "derivative": "analytic", "trajectories_per_update": 1, "reward_to_go": False, "gamma": 0.5,
        "baseline": False, "article_quirks": False, "features": None, "bias": False, "mean_window": 10,
        "world_size": 500.0, "target": None, "spawn_min_distance": 10.0, "step_size": 2.0, "max_steps": 40,
        "reach_distance": 5.0, "hello_world_target": "middle",
    }  # fmt: skip
    assert list(client.get(f"/v1/jobs/{job['id']}").json()["config"]) == list(job["config"])
