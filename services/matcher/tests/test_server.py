"""The Matcher server's HTTP layer, decoding, size checks and error replies,
against stand-in models (no torch, no weights). Run with
`python -m pytest services/matcher/tests`; `tests/cli/matcher_server.rs` runs
them under `cargo test`."""

import base64
import http.client
import io
import json
import os
import subprocess
import sys
import threading
import time

import pytest
from PIL import Image

HERE = os.path.dirname(os.path.abspath(__file__))
SERVER_DIR = os.path.dirname(HERE)
sys.path.insert(0, SERVER_DIR)

import matcher_model  # noqa: E402
import protocol  # noqa: E402
import server as matcher_server  # noqa: E402
from standin import ShiftStandIn  # noqa: E402


def png(image):
    out = io.BytesIO()
    image.save(out, format="PNG")
    return base64.b64encode(out.getvalue()).decode("ascii")


def unpng(text):
    return Image.open(io.BytesIO(base64.b64decode(text)))


def example(width=20, height=10, left=5):
    """A white example image, a mask of its `left` first columns, and a target
    of the same size with a dark right half."""
    reference = Image.new("RGB", (width, height), (240, 240, 240))
    mask = Image.new("L", (width, height), 0)
    mask.paste(255, (0, 0, left, height))
    target = Image.new("RGB", (width, height), (250, 200, 200))
    target.paste((10, 10, 10), (width // 2, 0, width, height))
    return reference, mask, target


def body(reference, mask, target, params=None):
    fields = {
        "reference_image": png(reference),
        "reference_mask": png(mask),
        "target_image": png(target),
    }
    if params is not None:
        fields["params"] = params
    return fields


class Running:
    """A server on 127.0.0.1, port 0, in a thread, stopped by `close`."""

    def __init__(self, model, **options):
        self.server = matcher_server.MatcherServer(
            ("127.0.0.1", 0), model, quiet=True, **options
        )
        self.port = self.server.server_address[1]
        self.thread = threading.Thread(
            target=self.server.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True
        )
        self.thread.start()

    def connection(self):
        return http.client.HTTPConnection("127.0.0.1", self.port, timeout=10)

    def request(self, method, path, payload=None, raw=None, headers=None, connection=None):
        """`(status, decoded JSON body, response)`; `payload` is sent as JSON."""
        conn = connection or self.connection()
        data = raw if raw is not None else (None if payload is None else json.dumps(payload).encode())
        conn.request(method, path, body=data, headers=headers or {})
        response = conn.getresponse()
        text = response.read()
        assert response.getheader("Content-Type") == "application/json", text
        return response.status, json.loads(text), response

    def close(self):
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def shift():
    running = Running(ShiftStandIn())
    yield running
    running.close()


def test_health_names_the_model_and_says_it_is_a_stand_in(shift):
    status, answer, _ = shift.request("GET", "/health")
    assert status == 200
    assert answer["status"] == "ok"
    assert answer["model"] == "stand-in-shift"
    assert answer["stand_in"] is True
    assert answer["protocol"] == matcher_server.PROTOCOL
    assert set(answer["settings"]["params"]) == {"dx", "dy"}
    assert answer["served"] == 0


def test_match_answers_a_grey_png_of_the_target_size(shift):
    reference, mask, _ = example()
    # A target twice the example's size: the stand-in scales the mask to it.
    target = Image.new("RGB", (40, 20), (1, 2, 3))
    status, answer, _ = shift.request("POST", "/match", body(reference, mask, target, {"dx": 3, "dy": -2}))
    assert status == 200, answer
    out = unpng(answer["mask"])
    assert out.format == "PNG" and out.mode == "L" and out.size == (40, 20)
    expected = [
        255 if 3 <= x < 13 and y < 18 else 0 for y in range(20) for x in range(40)
    ]
    assert list(out.getdata()) == expected
    assert answer["matched_pixels"] == expected.count(255)
    assert answer["model"] == "stand-in-shift" and answer["stand_in"] is True
    assert answer["seconds"] >= 0
    _, health, _ = shift.request("GET", "/health")
    assert health["served"] == 1


def test_the_reference_mask_is_used_as_sent_thresholded_at_127(shift):
    reference, _, target = example()
    # Grey levels on both sides of the threshold, in an RGB PNG: only luma
    # above 127 is the part, nothing else is made of it.
    mask = Image.new("RGB", (20, 10), (0, 0, 0))
    mask.paste((128, 128, 128), (0, 0, 4, 10))
    mask.paste((127, 127, 127), (4, 0, 8, 10))
    status, answer, _ = shift.request("POST", "/match", body(reference, mask, target))
    assert status == 200, answer
    row = list(unpng(answer["mask"]).getdata())[:20]
    assert row == [255] * 4 + [0] * 16


def test_data_urls_and_wrapped_base64_are_accepted(shift):
    reference, mask, target = example()
    fields = body(reference, mask, target)
    fields["reference_image"] = "data:image/png;base64," + fields["reference_image"]
    text = fields["target_image"]
    fields["target_image"] = "\n".join(text[i : i + 76] for i in range(0, len(text), 76))
    status, answer, _ = shift.request("POST", "/match", fields)
    assert status == 200, answer


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda b: b.pop("target_image"), "missing field `target_image`"),
        (lambda b: b.update(reference_mask=7), "`reference_mask` must be a base64 PNG string, got a number"),
        (lambda b: b.update(reference_image="!!!"), "`reference_image` is not valid base64"),
        (lambda b: b.update(target_image=base64.b64encode(b"not a png").decode()), "`target_image` does not decode as an image"),
        (lambda b: b.update(target_image=""), "`target_image` is empty"),
        (lambda b: b.update(params=[1]), "`params` must be a JSON object, got an array"),
        (lambda b: b.update(params={"points": 64}), "bad `params`: unknown params `points`: the stand-in accepts `dx` and `dy`"),
        (lambda b: b.update(params={"dx": 1.5}), "bad `params`: `dx` must be an integer, got 1.5"),
    ],
)
def test_bad_fields_are_400_naming_the_field(shift, change, message):
    fields = body(*example())
    change(fields)
    status, answer, _ = shift.request("POST", "/match", fields)
    assert status == 400
    assert message in answer["error"], answer


@pytest.mark.parametrize(
    "raw, message",
    [
        (b"{", "the body is not JSON"),
        (b"[1, 2]", "the body must be a JSON object with `reference_image`, `reference_mask`, `target_image`, got an array"),
        (b"\xff\xfe", "the body is not UTF-8 text"),
    ],
)
def test_bodies_that_are_not_a_json_object_are_400(shift, raw, message):
    status, answer, _ = shift.request("POST", "/match", raw=raw)
    assert status == 400
    assert message in answer["error"], answer


def test_the_example_mask_must_fit_the_example_and_hold_a_part(shift):
    reference, mask, target = example()
    status, answer, _ = shift.request("POST", "/match", body(reference, mask.crop((0, 0, 19, 10)), target))
    assert status == 400
    assert answer["error"].startswith("`reference_image` is 20x10 but `reference_mask` is 19x10"), answer
    empty = Image.new("L", (20, 10), 127)
    status, answer, _ = shift.request("POST", "/match", body(reference, empty, target))
    assert status == 400
    assert "`reference_mask` has no pixel above 127" in answer["error"], answer


def test_images_and_bodies_over_the_limits_are_413():
    running = Running(ShiftStandIn(), max_side=16, max_body=4000)
    try:
        reference, mask, target = example(width=20, height=10)
        status, answer, _ = running.request("POST", "/match", body(reference, mask, target))
        assert status == 413
        assert "`reference_image` is 20x10; each side must be between 1 and 16 pixels" in answer["error"]
        status, answer, response = running.request("POST", "/match", raw=b" " * 5000)
        assert status == 413
        assert "5000 bytes, more than this server's limit of 4000 bytes" in answer["error"]
        # The body was not read, so the connection is not reused.
        assert response.getheader("Connection") == "close"
    finally:
        running.close()


class Failing(ShiftStandIn):
    name = "stand-in-failing"

    def segment(self, reference_image, reference_mask, target_image, dx=0, dy=0):
        raise RuntimeError("CUDA out of memory (stand-in)")


class WrongSize(ShiftStandIn):
    name = "stand-in-wrong-size"

    def segment(self, reference_image, reference_mask, target_image, dx=0, dy=0):
        width, height = target_image.size
        return Image.new("L", (width + 1, height), 255)


class Refusing(ShiftStandIn):
    name = "stand-in-refusing"

    def segment(self, reference_image, reference_mask, target_image, dx=0, dy=0):
        raise protocol.CannotMatch("the part mask vanishes when scaled")


@pytest.mark.parametrize(
    "model, status, message",
    [
        (Failing(), 500, "the model failed: RuntimeError: CUDA out of memory (stand-in)"),
        (WrongSize(), 500, "the model failed: ModelError: the model answered a 21x10 mask for a 20x10 target"),
        (Refusing(), 422, "cannot match this request: the part mask vanishes when scaled"),
    ],
)
def test_model_failures_are_never_a_200(model, status, message, capsys):
    running = Running(model)
    try:
        got, answer, _ = running.request("POST", "/match", body(*example()))
        assert (got, answer) == (status, {"error": message})
        _, health, _ = running.request("GET", "/health")
        assert health["served"] == 0
    finally:
        running.close()


def test_a_bearer_token_guards_match_but_not_health():
    running = Running(ShiftStandIn(), api_key="s3cret")
    try:
        fields = body(*example())
        status, answer, _ = running.request("POST", "/match", fields)
        assert (status, answer) == (401, {"error": "missing or wrong bearer token"})
        status, answer, _ = running.request("POST", "/match", fields, headers={"Authorization": "Bearer nope"})
        assert status == 401 and "s3cret" not in json.dumps(answer)
        status, _, _ = running.request("POST", "/match", fields, headers={"Authorization": "Bearer s3cret"})
        assert status == 200
        status, _, _ = running.request("GET", "/health")
        assert status == 200
    finally:
        running.close()


def test_other_paths_and_methods_are_json_errors_on_a_kept_connection(shift):
    conn = shift.connection()
    status, answer, _ = shift.request("POST", "/segment", {"x": 1}, connection=conn)
    assert status == 404 and "POST /match and GET /health" in answer["error"]
    status, answer, response = shift.request("GET", "/match", connection=conn)
    assert status == 405 and response.getheader("Allow") == "POST"
    status, answer, response = shift.request("POST", "/health", {"x": 1}, connection=conn)
    assert status == 405 and response.getheader("Allow") == "GET"
    status, _, _ = shift.request("PUT", "/match", {"x": 1}, connection=conn)
    assert status == 405
    # The refused bodies were drained: the same connection still works.
    status, answer, _ = shift.request("POST", "/match", body(*example()), connection=conn)
    assert status == 200, answer
    status, _, _ = shift.request("GET", "/health?verbose=1", connection=conn)
    assert status == 200


class Counting(ShiftStandIn):
    """Records how many `segment` calls overlap."""

    def __init__(self):
        self.inside = 0
        self.most = 0
        self.guard = threading.Lock()

    def segment(self, *args, **kwargs):
        with self.guard:
            self.inside += 1
            self.most = max(self.most, self.inside)
        time.sleep(0.05)
        with self.guard:
            self.inside -= 1
        return ShiftStandIn.segment(self, *args, **kwargs)


def test_concurrent_requests_reach_the_model_one_at_a_time():
    model = Counting()
    running = Running(model)
    try:
        fields = body(*example())
        statuses = []

        def call():
            statuses.append(running.request("POST", "/match", fields)[0])

        threads = [threading.Thread(target=call) for _ in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert statuses == [200] * 4
        assert model.most == 1
    finally:
        running.close()


def test_the_command_line_refuses_incomplete_arguments(capsys, tmp_path):
    with pytest.raises(SystemExit):
        matcher_server.parse_args([])
    assert "--sam and --dinov2 are required" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        matcher_server.parse_args(["--stand-in", "shift", "--sam", "x.pth"])
    assert "--stand-in serves no weights" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        matcher_server.parse_args(["--stand-in", "shift", "--api-key-env", "TEXPRO_TEST_UNSET_VARIABLE"])
    assert "TEXPRO_TEST_UNSET_VARIABLE: that variable is not set" in capsys.readouterr().err
    args = matcher_server.parse_args(["--sam", str(tmp_path / "sam.pth"), "--dinov2", str(tmp_path / "d.pth")])
    with pytest.raises(SystemExit) as exit:
        matcher_server.load_model(args)
    assert "--sam `{}` is not a file".format(tmp_path / "sam.pth") in str(exit.value)


def test_the_part_level_settings_are_matchers_paco_part_ones():
    # scripts/paco_part.sh of aim-uofa/Matcher, over main_oss.py's defaults.
    s = matcher_model.PACO_PART
    assert (s["max_sample_iterations"], s["sample_range"]) == (128, (3, 6))
    assert s["use_box"] and s["use_points_or_centers"]
    assert (s["coverage_filter"], s["alpha"], s["beta"], s["exp"]) == (0.3, 0.5, 0.5, 0.0)
    assert s["num_merging_mask"] == 5 and matcher_model.INPUT_SIZE == 518
    assert (s["sam_size"], s["dinov2_size"]) == ("vit_h", "vit_large")
    model = matcher_model.PacoPartMatcher(matcher=None, device="cpu")
    json.dumps(model.settings())
    assert model.check_params({}) == {"seed": 0}
    with pytest.raises(ValueError, match="unknown params `points`: this Matcher server accepts `seed`"):
        model.check_params({"points": 64})


def test_the_script_prints_its_port_and_stops_when_stdin_closes():
    process = subprocess.Popen(
        [sys.executable, os.path.join(SERVER_DIR, "server.py"), "--stand-in", "shift", "--port", "0", "--exit-on-stdin-eof", "--quiet"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
    )
    try:
        line = process.stdout.readline().decode()
        assert line.startswith("listening on http://127.0.0.1:"), line
        assert "stand-in" in line
        port = int(line.split()[2].rsplit(":", 1)[1])
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
        conn.request("GET", "/health")
        assert json.loads(conn.getresponse().read())["model"] == "stand-in-shift"
        process.stdin.close()
        assert process.wait(timeout=10) == 0
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
