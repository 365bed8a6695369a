"""The operator's administration of participants and clients, through HTTP and as the plain
functions of ``app.market.participants`` on a real database session: editing a participant
(PATCH, a JSON merge patch of its name and bus), enabling a disabled one, and a client
rotating its own secret (POST /v1/auth/secret). Each writes an audit row."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import pytest
from market_api import OPERATOR_ID, OPERATOR_SECRET, START, T0, MarketClient, bid, market_client
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.auth import OPERATOR, Principal
from app.clock import iso
from app.market import participants as svc
from app.market.errors import Forbidden, Invalid, NotFound
from app.models import AuditEntry, Client

FAST = {"method": "centralized"}
PROBLEM = "application/problem+json"
MERGE_PATCH = {"Content-Type": "application/merge-patch+json"}


# ------------------------------------------------------------------------ helpers


def problem(r: Any, status: int, pointer: str | None = None) -> dict[str, Any]:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM), r.headers
    body = r.json()
    assert body["status"] == status, body
    if pointer is not None:
        assert body["errors"][0]["pointer"] == pointer, body
    return body


def token_status(m: MarketClient, client_id: str, secret: str) -> int:
    return m.client.post("/v1/auth/token", data={
        "grant_type": "client_credentials", "client_id": client_id,
        "client_secret": secret}).status_code


def audit_log(m: MarketClient, action: str) -> list[dict[str, Any]]:
    r = m.client.get("/v1/audit", params={"limit": 1000}, headers=m.operator())
    assert r.status_code == 200, r.text
    return [e for e in r.json()["items"] if e["action"] == action]


def public(p: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in p.items() if k != "client_secret"}


@contextmanager
def session(m: MarketClient) -> Iterator[Session]:
    """One transaction on the market's database (committed at the end)."""
    with m.app.state.market.factory() as db, db.begin():
        yield db


def operator_principal(db: Session) -> Principal:
    c = db.scalar(select(Client).where(Client.client_id == OPERATOR_ID))
    assert c is not None
    return Principal(c.id, c.client_id, OPERATOR, None)


def participant_principal(db: Session, participant_id: int) -> Principal:
    c = svc.client_of(db, participant_id)
    return Principal(c.id, c.client_id, c.scope, participant_id)


def entries(db: Session, action: str) -> list[AuditEntry]:
    return list(db.scalars(select(AuditEntry).where(AuditEntry.action == action)
                           .order_by(AuditEntry.id)))


# ------------------------------------------------------------------------ editing


def test_the_operator_chooses_a_flexible_loads_baseline_method(tmp_path):
    """x_of_y for every participant at first; the operator sets meter_before (audited, from
    and to); a participant cannot (403), and a battery has none (422: it delivers what its
    meter exports)."""
    with market_client(tmp_path, **FAST) as m:
        p = m.register(bus=2)
        assert p["baseline"] == "x_of_y"
        op = m.operator()
        url = f"/v1/participants/{p['id']}"
        r = m.client.patch(url, json={"baseline": "meter_before"}, headers=op)
        assert r.status_code == 200 and r.json()["baseline"] == "meter_before", r.text
        assert m.client.get(url, headers=m.login(p)).json()["baseline"] == "meter_before"
        assert m.client.patch(url, json={"baseline": "declared"},
                              headers=m.login(p)).status_code == 403
        (edit,) = audit_log(m, "participant.edit")
        assert edit["detail"] == {"baseline": {"from": "x_of_y", "to": "meter_before"}}
        r = m.client.post("/v1/participants", headers=op, json={
            "name": "b", "bus": 9, "kind": "storage", "energy_mwh": 0.5, "charge_mw": 0.2,
            "discharge_mw": 0.2, "charge_efficiency": 0.9, "discharge_efficiency": 0.9})
        assert r.status_code == 201, r.text
        problem(m.client.patch(f"/v1/participants/{r.json()['id']}",
                               json={"baseline": "declared"}, headers=op), 422, "/baseline")


def test_the_operator_edits_a_participants_name_and_bus(tmp_path, database_url):
    with market_client(tmp_path, database_url=database_url, **FAST) as m:
        p = m.register(bus=2, name="Lebanon High School")
        op = m.operator()
        url = f"/v1/participants/{p['id']}"
        r = m.client.patch(url, content='{"name": "Lebanon High School (gym)"}',
                           headers=op | MERGE_PATCH)
        assert r.status_code == 200, r.text
        assert r.json() == public(p) | {"name": "Lebanon High School (gym)"}
        r = m.client.patch(url, json={"bus": 6}, headers=op)  # application/json as well
        assert r.status_code == 200, r.text
        assert r.json() == public(p) | {"name": "Lebanon High School (gym)", "bus": 6}
        assert m.client.get(url, headers=m.login(p)).json()["bus"] == 6
        # Nothing sent, or nothing different: unchanged, and nothing to audit.
        for body in ({}, {"bus": 6}):
            r = m.client.patch(url, json=body, headers=op)
            assert (r.status_code, r.json()["bus"]) == (200, 6), r.text

        edits = audit_log(m, "participant.edit")
        assert [(e["actor"], e["subject"], e["detail"]) for e in edits] == [
            (OPERATOR_ID, f"participant/{p['id']}",
             {"name": {"from": "Lebanon High School", "to": "Lebanon High School (gym)"}}),
            (OPERATOR_ID, f"participant/{p['id']}", {"bus": {"from": 2, "to": 6}})]
        assert edits[0]["at"] == iso(START)

        # The next run takes the participant at its new bus.
        r = m.client.post("/v1/bids", json=bid(T0), headers=m.login(p))
        assert r.status_code == 201, r.text
        run = m.clear()
        assert run["status"] == "succeeded", run
        r = m.client.get(f"/v1/runs/{run['id']}/inputs", headers=op)
        assert r.json()["inputs"]["participants"] == [
            {"participant_id": p["id"], "bus": 6, "name": "Lebanon High School (gym)",
             "kind": "flexible_load"}]


@pytest.mark.parametrize(("body", "pointer"), [
    pytest.param({"bus": 4}, "/bus", id="bus-without-load"),
    pytest.param({"bus": 99}, "/bus", id="bus-not-of-the-feeder"),
    pytest.param({"bus": "6"}, "/bus", id="bus-a-string"),
    pytest.param({"bus": None}, "/bus", id="bus-null"),
    pytest.param({"name": ""}, "/name", id="name-empty"),
    pytest.param({"name": None}, "/name", id="name-null"),
    pytest.param({"name": "a\x01b"}, "/name", id="name-control-character"),
    pytest.param({"name": "x" * 201}, "/name", id="name-too-long"),
    pytest.param({"name": "ok", "kind": "battery"}, "/kind", id="unknown-member"),
    pytest.param({"baseline": "average"}, "/baseline", id="baseline-unknown"),
    pytest.param({"baseline": None}, "/baseline", id="baseline-null"),
])
def test_a_bad_edit_is_422_naming_the_field_and_changes_nothing(tmp_path, body, pointer):
    with market_client(tmp_path, **FAST) as m:
        p = m.register(bus=2)
        op = m.operator()
        url = f"/v1/participants/{p['id']}"
        problem(m.client.patch(url, json=body, headers=op), 422, pointer)
        assert m.client.get(url, headers=op).json() == public(p)
        assert audit_log(m, "participant.edit") == []


def test_editing_an_unknown_participant_is_404_and_a_participant_may_not_edit(tmp_path):
    with market_client(tmp_path, **FAST) as m:
        p = m.register(bus=2)
        problem(m.client.patch("/v1/participants/999", json={"name": "x"},
                               headers=m.operator()), 404)
        h = m.login(p)
        for target in (p["id"], 999):
            body = problem(m.client.patch(f"/v1/participants/{target}", json={"bus": 3},
                                          headers=h), 403)
            assert body["detail"] == "this needs the operator scope"
        assert m.client.get(f"/v1/participants/{p['id']}", headers=h).json() == public(p)


def test_edit_as_a_function(tmp_path):
    with market_client(tmp_path, **FAST) as m:
        p = m.register(bus=2)
        feeder = m.app.state.market.feeder
        with session(m) as db:
            who = operator_principal(db)
            with pytest.raises(Invalid) as bad:
                svc.edit(db, feeder, who, p["id"], START, bus=4)
            assert bad.value.errors[0]["pointer"] == "/bus"
            with pytest.raises(NotFound):
                svc.edit(db, feeder, who, 999, START, name="x")
            edited = svc.edit(db, feeder, who, p["id"], START, name="renamed", bus=9)
            assert (edited.name, edited.bus) == ("renamed", 9)
            svc.edit(db, feeder, who, p["id"], START)  # nothing: no audit row
        with session(m) as db:
            (e,) = entries(db, "participant.edit")
            assert (e.actor, e.subject, e.detail) == (OPERATOR_ID, f"participant/{p['id']}", {
                "name": {"from": "bus 2", "to": "renamed"}, "bus": {"from": 2, "to": 9}})


# ------------------------------------------------------------------------ enabling


def test_enabling_a_disabled_participant_lets_it_bid_again(tmp_path, database_url):
    with market_client(tmp_path, database_url=database_url, **FAST) as m:
        p = m.register(bus=2)
        op = m.operator()
        h = m.login(p)
        r = m.client.post(f"/v1/participants/{p['id']}/disable", json={"reason": "moved"},
                          headers=op)
        assert r.status_code == 200 and r.json()["enabled"] is False, r.text
        # While disabled: its token and its credentials are refused.
        problem(m.client.post("/v1/bids", json=bid(T0), headers=h), 401)
        assert token_status(m, p["client_id"], p["client_secret"]) == 401

        r = m.client.post(f"/v1/participants/{p['id']}/enable",
                          json={"reason": "back in the territory"}, headers=op)
        assert r.status_code == 200, r.text
        assert r.json() == public(p)  # enabled, no disabled_at
        problem(m.client.post("/v1/bids", json=bid(T0), headers=h), 401)  # revoked stays so
        r = m.client.post("/v1/bids", json=bid(T0), headers=m.login(p))  # the same secret
        assert r.status_code == 201, r.text
        # Enabling an enabled one changes nothing (as disabling a disabled one).
        r = m.client.post(f"/v1/participants/{p['id']}/enable", headers=op)
        assert (r.status_code, r.json()) == (200, public(p))
        r = m.client.get("/v1/participants", params={"enabled": "true"}, headers=op)
        assert [x["id"] for x in r.json()["items"]] == [p["id"]]

        (e,) = audit_log(m, "participant.enable")
        assert (e["actor"], e["subject"], e["detail"]) == (
            OPERATOR_ID, f"participant/{p['id']}", {"reason": "back in the territory"})
        assert len(audit_log(m, "participant.disable")) == 1


def test_enabling_is_the_operators_and_an_unknown_participant_is_404(tmp_path):
    with market_client(tmp_path, **FAST) as m:
        p = m.register(bus=2)
        problem(m.client.post("/v1/participants/999/enable", headers=m.operator()), 404)
        problem(m.client.post(f"/v1/participants/{p['id']}/enable", headers=m.login(p)), 403)
        problem(m.client.post(f"/v1/participants/{p['id']}/enable", json={"reason": 5},
                              headers=m.operator()), 422, "/reason")


def test_enable_as_a_function(tmp_path):
    with market_client(tmp_path, **FAST) as m:
        p = m.register(bus=3)
        feeder = m.app.state.market.feeder
        with session(m) as db:
            who = operator_principal(db)
            svc.disable(db, feeder, who, p["id"], START, "test")
            back = svc.enable(db, feeder, who, p["id"], START, "test over")
            assert (back.enabled, back.disabled_at) == (True, None)
            assert svc.client_of(db, p["id"]).enabled is True
            svc.enable(db, feeder, who, p["id"], START)  # already: nothing
            with pytest.raises(NotFound):
                svc.enable(db, feeder, who, 999, START)
        with session(m) as db:
            (e,) = entries(db, "participant.enable")
            assert (e.actor, e.subject, e.detail) == (OPERATOR_ID, f"participant/{p['id']}",
                                                      {"reason": "test over"})
        assert token_status(m, p["client_id"], p["client_secret"]) == 200


# ------------------------------------------------------------------------ own secret


def test_a_participant_rotates_its_own_secret(tmp_path, database_url):
    with market_client(tmp_path, database_url=database_url, **FAST) as m:
        p = m.register(bus=2)
        h = m.login(p)
        body = problem(m.client.post("/v1/auth/secret", json={"current_secret": "wrong"},
                                     headers=h), 403, "/current_secret")
        assert "current_secret" in body["detail"]
        r = m.client.post("/v1/auth/secret", json={"current_secret": p["client_secret"]},
                          headers=h)
        assert r.status_code == 200, r.text
        assert r.headers["cache-control"] == "no-store"
        new = r.json()
        assert set(new) == {"client_id", "scope", "client_secret"}
        assert (new["client_id"], new["scope"]) == (p["client_id"], "participant")
        assert new["client_secret"] != p["client_secret"] and len(new["client_secret"]) >= 32
        # The old secret and every token of the client stop working; the new one works.
        problem(m.client.get("/v1/bids", headers=h), 401)
        assert token_status(m, p["client_id"], p["client_secret"]) == 401
        assert token_status(m, p["client_id"], new["client_secret"]) == 200

        (e,) = audit_log(m, "client.rotate_own_secret")
        assert (e["actor"], e["subject"], e["detail"]) == (
            p["client_id"], f"participant/{p['id']}",
            {"client_id": p["client_id"], "secret": "generated"})
        assert new["client_secret"] not in str(e)


def test_the_operator_rotates_its_own_secret_to_one_it_chose(tmp_path, database_url):
    with market_client(tmp_path, database_url=database_url, **FAST) as m:
        op = m.operator()
        chosen = "the-operators-new-secret-0042"
        problem(m.client.post("/v1/auth/secret", json={
            "current_secret": OPERATOR_SECRET, "new_secret": "short"}, headers=op),
            422, "/new_secret")
        problem(m.client.post("/v1/auth/secret", json={
            "current_secret": OPERATOR_SECRET, "new_secret": "has a space in it!"},
            headers=op), 422, "/new_secret")
        problem(m.client.post("/v1/auth/secret", json={}, headers=op), 422, "/current_secret")
        assert token_status(m, OPERATOR_ID, OPERATOR_SECRET) == 200  # nothing rotated yet
        r = m.client.post("/v1/auth/secret", json={"current_secret": OPERATOR_SECRET,
                                                   "new_secret": chosen}, headers=op)
        assert r.status_code == 200, r.text
        assert r.json() == {"client_id": OPERATOR_ID, "scope": "operator",
                            "client_secret": chosen}
        problem(m.client.get("/v1/participants", headers=op), 401)
        assert token_status(m, OPERATOR_ID, OPERATOR_SECRET) == 401
        assert token_status(m, OPERATOR_ID, chosen) == 200
        op = {"Authorization": "Bearer " + m.token(OPERATOR_ID, chosen)}
        r = m.client.get("/v1/audit", headers=op)
        (e,) = [e for e in r.json()["items"] if e["action"] == "client.rotate_own_secret"]
        assert (e["actor"], e["subject"], e["detail"]) == (
            OPERATOR_ID, f"client/{OPERATOR_ID}", {"client_id": OPERATOR_ID,
                                                   "secret": "chosen"})
        assert chosen not in str(e)


def test_a_rotated_operator_secret_survives_a_restart(tmp_path):
    """The service starts again with the same DEMPC_OPERATOR_CLIENT_SECRET: the rotated
    secret stays (a start-up brought the settings' secret back); a changed setting is
    applied."""
    chosen = "the-operators-new-secret-0042"
    with market_client(tmp_path, **FAST) as m:
        r = m.client.post("/v1/auth/secret", json={"current_secret": OPERATOR_SECRET,
                                                   "new_secret": chosen}, headers=m.operator())
        assert r.status_code == 200, r.text
    with market_client(tmp_path, **FAST) as m:  # the same database and settings
        assert token_status(m, OPERATOR_ID, OPERATOR_SECRET) == 401
        assert token_status(m, OPERATOR_ID, chosen) == 200
    changed = "a-secret-set-in-the-environment-7"
    with market_client(tmp_path, operator_client_secret=changed, **FAST) as m:
        assert token_status(m, OPERATOR_ID, chosen) == 401
        assert token_status(m, OPERATOR_ID, changed) == 200


def test_rotating_ones_own_secret_needs_a_token(tmp_path):
    with market_client(tmp_path, **FAST) as m:
        r = m.client.post("/v1/auth/secret", json={"current_secret": OPERATOR_SECRET})
        problem(r, 401)
        assert token_status(m, OPERATOR_ID, OPERATOR_SECRET) == 200


def test_rotate_own_as_a_function(tmp_path):
    with market_client(tmp_path, **FAST) as m:
        p = m.register(bus=6)
        with session(m) as db:
            who = participant_principal(db, p["id"])
            with pytest.raises(Forbidden):
                svc.rotate_own(db, who, "not-the-secret", START)
            with pytest.raises(Invalid) as bad:
                svc.rotate_own(db, who, p["client_secret"], START, "fifteen-chars!!")
            assert bad.value.errors[0]["pointer"] == "/new_secret"
            client, secret = svc.rotate_own(db, who, p["client_secret"], START,
                                            "sixteen-chars!!!")
            assert (client.client_id, secret) == (p["client_id"], "sixteen-chars!!!")
        with session(m) as db:
            (e,) = entries(db, "client.rotate_own_secret")
            assert (e.actor, e.subject, e.detail) == (
                p["client_id"], f"participant/{p['id']}",
                {"client_id": p["client_id"], "secret": "chosen"})
        assert token_status(m, p["client_id"], p["client_secret"]) == 401
        assert token_status(m, p["client_id"], "sixteen-chars!!!") == 200
