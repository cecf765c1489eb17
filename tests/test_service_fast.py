"""The app's error branches in this process, on a stub pipeline (fast tier): loading, busy,
deadline, a failing frame, oversized bodies with and without Content-Length, demonstrations'
refusals, and the README's auth table held endpoint by endpoint. The same branches through a
real uvicorn server are in test_service_predict.py (end-to-end tier)."""

from __future__ import annotations

import json
import re
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from starlette.testclient import TestClient

from warpgrasp.frames import CameraIntrinsics, encode_png
from warpgrasp.service.app import create_app
from warpgrasp.settings import Settings

from .stubs import StubPipeline, stub_service

README = Path(__file__).resolve().parents[1] / "README.md"
CAMERA = CameraIntrinsics(64, 48, 60.0, 60.0, 32.0, 24.0, 0.001)


def frame_form(**override):
    color = np.full((48, 64, 3), 128, np.uint8)
    depth = np.full((48, 64), 700, np.uint16)
    files = {
        "color": ("c.png", encode_png(color), "image/png"),
        "depth": ("d.png", encode_png(depth), "image/png"),
    }
    data = {"camera": json.dumps(CAMERA.to_json())}
    for k, v in override.items():
        (files if k in ("color", "depth") else data)[k] = v
    return {"files": files, "data": data}


def demo_form(**override):
    form = frame_form()
    form["data"].update(
        {"category": "mug", "name": "mine", "gripper_pose": json.dumps(np.eye(4).tolist())}
    )
    form["data"].update(override)
    return form


def test_a_frame_round_trips_through_the_stub() -> None:
    with stub_service() as (client, stub):
        r = client.post("/predict", **frame_form())
    assert r.status_code == 200, r.text
    assert r.json()["objects"] == [] and r.headers["x-request-id"]
    assert stub.frames[-1].color.shape == (48, 64, 3)


def test_every_endpoint_that_needs_the_models_answers_503_before_they_are_loaded() -> None:
    """No lifespan has run: the state of a service still loading. Each answer is a 503 with
    Retry-After, never a 500 from state that does not exist yet."""
    app = create_app(Settings(), build=lambda s, d: ({}, StubPipeline()))
    client = TestClient(app, raise_server_exceptions=False)  # not entered: start-up not run
    for method, path, form in [
        ("POST", "/predict", frame_form()),
        ("POST", "/viewer", {"files": {**frame_form()["files"], "camera": ("c.json", b"{}")}}),
        ("POST", "/v1/demonstrations", demo_form()),
        ("DELETE", "/v1/demonstrations/mine", {}),
    ]:
        r = client.request(method, path, **form)
        assert r.status_code == 503, (method, path, r.status_code, r.text)
        assert "loading" in r.json()["detail"] and int(r.headers["retry-after"]) >= 1
    assert client.get("/readyz").status_code == 503
    assert client.get("/v1/demonstrations").json() == {"demonstrations": []}
    assert client.get("/v1/models").status_code == 200


def test_a_failing_frame_is_a_500_that_points_at_the_request_id_and_the_service_goes_on() -> None:
    with stub_service() as (client, stub):
        stub.fail = RuntimeError("boom")
        r = client.post("/predict", **frame_form())
        assert r.status_code == 500 and "X-Request-ID" in r.json()["detail"]
        assert "boom" not in r.text  # internals stay in the log
        stub.fail = None
        assert client.post("/predict", **frame_form()).status_code == 200


def test_busy_is_503_with_retry_after_and_the_slot_comes_back() -> None:
    """One worker, no queue: while a frame is in the worker the next is refused; once it is
    done the next is taken. Gated by an event, not by how long a frame takes."""
    with stub_service(workers=1, queue_size=0) as (client, stub):
        stub.gate = threading.Event()
        first: list[int] = []
        t = threading.Thread(
            target=lambda: first.append(client.post("/predict", **frame_form()).status_code)
        )
        t.start()
        assert stub.entered.wait(10)
        busy = client.post("/predict", **frame_form())
        assert busy.status_code == 503 and int(busy.headers["retry-after"]) >= 1
        assert "busy" in busy.json()["detail"]
        stub.gate.set()
        t.join(10)
        assert first == [200]
        assert client.post("/predict", **frame_form()).status_code == 200


def test_past_the_deadline_504_and_the_abandoned_work_keeps_its_slot() -> None:
    with stub_service(workers=1, queue_size=0, deadline_s=0.05) as (client, stub):
        stub.gate = threading.Event()
        r = client.post("/predict", **frame_form())
        assert r.status_code == 504 and "WARPGRASP_DEADLINE_S" in r.json()["detail"]
        busy = client.post("/predict", **frame_form())  # the worker still holds the frame
        assert busy.status_code == 503
        in_flight = client.app.app.state.warpgrasp.admission  # type: ignore[attr-defined]
        assert in_flight.in_flight == 1
        stub.gate.set()
        for _ in range(1000):  # the worker finishes and frees the slot
            if in_flight.in_flight == 0:
                break
            threading.Event().wait(0.01)
        assert in_flight.in_flight == 0
        stub.gate = None
        assert client.post("/predict", **frame_form()).status_code == 200


@pytest.mark.parametrize("chunked", [False, True], ids=["content-length", "chunked"])
def test_an_oversized_body_is_413_with_or_without_content_length(chunked: bool) -> None:
    """Without Content-Length the body is counted as it arrives. FastAPI turns any exception
    raised while it reads a form into a 400, so the limit must answer before the app does."""
    blob = bytes(1024 * 1024 + 10)  # over a 1 MB limit

    def chunks():
        for i in range(0, len(blob), 64 * 1024):
            yield blob[i : i + 64 * 1024]

    with stub_service(max_upload_mb=1.0) as (client, stub):
        body = b"--x\r\ncontent-disposition: form-data; name=color\r\n\r\n" + blob
        headers = {"content-type": "multipart/form-data; boundary=x"}
        r = client.post("/predict", content=chunks() if chunked else body, headers=headers)
        assert r.status_code == 413, r.text
        assert "limit" in r.json()["detail"] and "WARPGRASP_MAX_UPLOAD_MB" in r.json()["detail"]
        assert stub.frames == []
        assert client.post("/predict", **frame_form()).status_code == 200


@pytest.mark.parametrize(
    ("override", "field"),
    [
        ({"gripper_pose": "{"}, "gripper_pose"),
        ({"gripper_pose": "{}"}, "gripper_pose"),
        ({"gripper_pose": json.dumps({"matrix": [[1, 0], [0, 1]]})}, "gripper_pose"),
        ({"gripper_pose": json.dumps([[1, 2, 3]])}, "gripper_pose"),
        ({"gripper_pose": "NaN"}, "gripper_pose"),
        ({"box": "[1, 2, 3]"}, "box"),
        ({"box": "nonsense"}, "box"),
        ({"pixel": "[1]"}, "pixel"),
        ({"pixel": '{"x": 1}'}, "pixel"),
        ({"frame_of_pose": "base"}, "frame_of_pose"),
        ({"camera": "{}"}, "camera"),
    ],
)
def test_bad_demonstrations_are_a_named_422(override, field) -> None:
    with stub_service() as (client, _):
        r = client.post("/v1/demonstrations", **demo_form(**override))
    assert r.status_code == 422, (override, r.status_code, r.text)
    assert r.json()["field"] == field


def demonstration(name: str, **metadata) -> Any:
    from warpgrasp.models.grasping.demonstration import Demonstration

    return Demonstration(
        name=name,
        category="mug",
        gripper="robotiq_2f85",
        grasp_in_object=np.eye(4),
        points_gripper=np.zeros((3, 3)),
        canonical_indices=np.arange(3),
        width_m=0.05,
        latent=np.zeros(2),
        scale=np.ones(3),
        metadata=metadata,
    )


def test_no_infinity_reaches_a_demonstration_answer(tmp_path, monkeypatch) -> None:
    """A recorded demonstration whose metadata holds a non-finite number (a self-check that
    failed, as files written before it was recorded as None do) answers 201 with null, not a
    500 after the file is saved; the listing says null too."""
    import warpgrasp.pipelines.demonstrations as demos_module

    bad = {"self_error_mm": float("inf"), "source": "user", "extra": [1.0, float("nan")]}
    demonstration("old", **bad).save(tmp_path / "old.npz")
    monkeypatch.setattr(
        demos_module, "record_demonstration", lambda *a, **k: demonstration("new", **bad)
    )
    with stub_service(demonstrations_dir=tmp_path) as (client, stub):
        assert [d.name for d in stub.user_demos] == ["old"]
        posted = client.post("/v1/demonstrations", **demo_form(name="new"))
        listed = client.get("/v1/demonstrations")
    assert posted.status_code == 201, posted.text
    assert posted.json()["self_error_mm"] is None and posted.json()["extra"] == [1.0, None]
    assert listed.status_code == 200
    assert [d["self_error_mm"] for d in listed.json()["demonstrations"]] == [None, None]


def test_a_demonstrations_folder_that_does_not_exist_yet_is_made(tmp_path) -> None:
    folder = tmp_path / "not" / "yet" / "there"
    with stub_service(demonstrations_dir=folder) as (client, _):
        assert client.get("/v1/demonstrations").json() == {"demonstrations": []}
    assert folder.is_dir()


def test_deleting_demonstrations_by_name() -> None:
    with stub_service() as (client, _):
        assert client.delete("/v1/demonstrations/nobody").status_code == 404
        r = client.delete("/v1/demonstrations/..%2Fescape")
        assert r.status_code in (404, 422) and "detail" in r.json()


demo_text = st.one_of(
    st.text(max_size=60),
    st.recursive(
        st.none() | st.booleans() | st.floats() | st.integers() | st.text(max_size=5),
        lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=8), inner),
        max_leaves=20,
    ).map(json.dumps),
)


@settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck))
@given(gripper_pose=demo_text, box=st.none() | demo_text, pixel=st.none() | demo_text)
def test_fuzzed_demonstration_fields_never_get_a_500(gripper_pose, box, pixel) -> None:
    """A valid frame, and pose / box / pixel fields from arbitrary text and JSON (NaN and
    infinities included): every answer below 500. The stub pipeline refuses the demonstration
    itself, so what this reaches is the parsing in front of it."""
    fields = {"gripper_pose": gripper_pose}
    if box is not None:
        fields["box"] = box
    if pixel is not None:
        fields["pixel"] = pixel
    r = _FUZZ_CLIENT.post("/v1/demonstrations", **demo_form(**fields))
    assert r.status_code < 500, (fields, r.text)


_FUZZ_CLIENT: TestClient


@pytest.fixture(scope="module", autouse=True)
def _fuzz_client():
    global _FUZZ_CLIENT
    with stub_service() as (client, _):
        _FUZZ_CLIENT = client
        yield


def readme_auth_table() -> dict[tuple[str, str], bool]:
    """The README's auth table: (method, path) -> whether the key is needed."""
    text = README.read_text()
    section = text.split("### Authentication", 1)[1].split("\n#", 1)[0]
    rows = re.findall(r"^\| `(GET|POST|DELETE|HEAD) ([^`]+)` \| (yes|no) \|", section, re.M)
    assert rows, "the README's auth table is missing"
    return {(m, p): need == "yes" for m, p, need in rows}


def test_the_readme_auth_table_holds_for_every_endpoint() -> None:
    table = readme_auth_table()
    with stub_service(api_key="s3cret") as (client, _):
        routes = {
            (method, route.path)
            for route in client.app.app.routes  # type: ignore[attr-defined]
            for method in getattr(route, "methods", ()) or ()
            if method != "HEAD"
        }
        assert routes == set(table), "README auth table and the app's routes differ"
        for (method, path), needs_key in sorted(table.items()):
            url = path.replace("{name}", "nobody")
            bare = client.request(method, url)
            keyed = client.request(method, url, headers={"Authorization": "Bearer s3cret"})
            wrong = client.request(method, url, headers={"Authorization": "Bearer s3cre"})
            if needs_key:
                assert bare.status_code == 401 and wrong.status_code == 401, (method, path)
                assert bare.headers["www-authenticate"] == "Bearer"
                assert keyed.status_code != 401, (method, path)
            else:
                assert bare.status_code != 401 and wrong.status_code != 401, (method, path)
    with stub_service() as (client, _):  # no key configured: nothing asks for one
        for method, path in table:
            assert client.request(method, path.replace("{name}", "x")).status_code != 401


def test_a_demonstration_another_process_saves_is_used_from_the_next_frame(tmp_path) -> None:
    """Replicas (Ray Serve, or a `warpgrasp demo add` beside a running server) share the
    folder: a file saved or removed there reaches the pipeline before the next frame, and the
    pipeline is not handed the same list again while nothing changed."""
    from warpgrasp.pipelines.demonstrations import DemonstrationStore

    frame = frame_form()
    with stub_service(demonstrations_dir=tmp_path) as (client, stub):
        assert stub.user_demos == []
        other = DemonstrationStore(tmp_path)  # another process's view of the folder
        other.save(demonstration("from_elsewhere", source="user"))
        assert client.post("/predict", **frame).status_code == 200
        assert [d.name for d in stub.user_demos] == ["from_elsewhere"]
        handed = stub.user_demos
        assert client.post("/predict", **frame).status_code == 200
        assert stub.user_demos is handed  # unchanged folder: not reloaded
        models = client.get("/v1/models").json()
        other.delete("from_elsewhere")
        assert client.post("/predict", **frame).status_code == 200
        assert stub.user_demos == []
    assert models["version"]


def place_form(request: Any) -> dict[str, Any]:
    form = frame_form()
    form["data"]["request"] = request if isinstance(request, str) else json.dumps(request)
    return form


def test_place_requests_are_checked_and_a_missing_child_is_a_422_naming_it() -> None:
    with stub_service() as (client, stub):
        r = client.post("/v1/place", **place_form({"child": "mug", "parent": "mug_tree"}))
        assert r.status_code == 422 and r.json()["field"] == "child", r.text
        assert "no mug in the frame" in r.json()["detail"]
        assert stub.place_requests[-1].parent == "mug_tree"
        for bad, where in [
            ("{not json", "request"),
            ({"child": "mug"}, "request.parent"),
            ({"child": "mug", "parent": "mug_tree", "child_id": -1}, "request.child_id"),
            ({"child": "mug", "parent": "mug_tree", "colour": "red"}, "request.colour"),
        ]:
            r = client.post("/v1/place", **place_form(bad))
            assert r.status_code == 422 and r.json()["field"] == "request", (bad, r.text)
            if where != "request":
                assert r.json()["detail"].startswith(where), r.text
        form = place_form({"child": "mug", "parent": "mug_tree"})
        del form["data"]["request"]
        assert client.post("/v1/place", **form).status_code == 422
        stub.fail = RuntimeError("boom")
        r = client.post("/v1/place", **place_form({"child": "mug", "parent": "mug_tree"}))
        assert r.status_code == 500 and "boom" not in r.text


def place_demo_form(**fields: str) -> dict[str, Any]:
    form = frame_form()
    form["data"].update({"child": "bowl", "parent": "mug", "name": "mine", **fields})
    return form


def test_place_demonstrations_are_checked_recorded_listed_and_removed(tmp_path, monkeypatch):
    """POST /v1/place-demonstrations hands the recorder what the form says (a fake recorder at
    the seam: the real one fits objects), saves the file beside the grasp demonstrations and
    gives it to the pipeline; a taken name is a 409, bad fields a 422 naming the field, and
    only the user's demonstrations can be removed."""
    import copy

    import warpgrasp.pipelines.place_demonstrations as recorder
    from warpgrasp.pipelines.placement import PlacementError, bundled_placements

    calls: list[dict[str, Any]] = []

    def fake_record(pipeline, frame, child, parent, name, child_px, parent_px, motion, pre, world):
        calls.append(dict(child=child, child_px=child_px, parent_px=parent_px, motion=motion,
                          pre=pre, world=world))  # fmt: skip
        if child == "giraffe":
            raise PlacementError("child", "no category 'giraffe'")
        demo = copy.deepcopy(next(d for d in bundled_placements() if d.name == "bowl_on_mug"))
        demo.name, demo.metadata = name, {"source": "user", "self_error_mm": 1.5}
        return demo

    monkeypatch.setattr(recorder, "record_place_demonstration", fake_record)
    with stub_service(demonstrations_dir=tmp_path) as (client, stub):
        listed = client.get("/v1/place-demonstrations").json()["place_demonstrations"]
        assert {(d["name"], d["source"]) for d in listed} == {
            ("bowl_on_mug", "bundled"), ("bottle_in_box", "bundled"), ("mug_on_tree", "bundled")
        }  # fmt: skip
        motion = np.eye(4)
        motion[:3, 3] = [0.1, 0.0, 0.05]
        r = client.post(
            "/v1/place-demonstrations",
            **place_demo_form(
                motion=json.dumps(motion.tolist()), child_pixel="[3, 4]", pre_place="[0, 0, 0.05]",
                frame_of_pose="world",
            ),
        )  # fmt: skip
        assert r.status_code == 201, r.text
        assert (r.json()["name"], r.json()["source"], r.json()["points"]) == ("mine", "user", 100)
        assert calls[-1] == dict(child="bowl", child_px=(3, 4), parent_px=None,
                                 motion=motion.tolist(), pre=[0.0, 0.0, 0.05], world=True)  # fmt: skip
        assert (tmp_path / "placements" / "mine.npz").exists()
        assert [d.name for d in stub.user_placements] == ["mine"]
        listed = client.get("/v1/place-demonstrations").json()["place_demonstrations"]
        assert ("mine", "user") in {(d["name"], d["source"]) for d in listed}
        for taken in ("mine", "bowl_on_mug"):
            r = client.post("/v1/place-demonstrations", **place_demo_form(name=taken))
            assert r.status_code == 409 and r.json()["field"] == "name", r.text
        n_calls = len(calls)
        for field, value in [
            ("child_pixel", "[1]"),
            ("parent_pixel", "nope"),
            ("pre_place", "[0, 0]"),
            ("motion", "{not json"),
            ("frame_of_pose", "sky"),
            ("name", "../evil"),
        ]:
            r = client.post("/v1/place-demonstrations", **place_demo_form(**{field: value}))
            assert r.status_code == 422 and r.json()["field"] == field, (field, r.text)
        assert len(calls) == n_calls  # none of them reached the recorder
        r = client.post("/v1/place-demonstrations", **place_demo_form(child="giraffe", name="g"))
        assert r.status_code == 422 and r.json()["field"] == "child", r.text
        assert not (tmp_path / "placements" / "g.npz").exists()
        r = client.delete("/v1/place-demonstrations/bowl_on_mug")
        assert r.status_code == 409, r.text
        assert client.delete("/v1/place-demonstrations/nobody").status_code == 404
        assert client.delete("/v1/place-demonstrations/mine").status_code == 200
        assert not (tmp_path / "placements" / "mine.npz").exists()
        assert stub.user_placements == []
