"""The Access-i twin as strict, robust and complete as the scanner (issue 20): peers that stall
or flood it, malformed requests, the licence, host control, and the public ``accessi``
package's own flow (what its test script checks against Siemens' simulator), on loopback."""

from __future__ import annotations

import asyncio
import base64
import json
import socket
import ssl
import time

import numpy as np
import pytest
import requests

from sunram_lab.hardware.accessi import DEFAULT_LICENCE
from sunram_lab.twin.accessi import AccessiTwin, AccessiTwinSettings

pytestmark = pytest.mark.usefixtures("nothing_left_behind")

LICENCE = "site-licence"


def _flat(plane):
    return np.full(plane.shape, 0.5)


@pytest.fixture(autouse=True)
def no_proxy(monkeypatch):
    for var in ("HTTPS_PROXY", "https_proxy", "HTTP_PROXY", "http_proxy", "ALL_PROXY", "all_proxy"):
        monkeypatch.delenv(var, raising=False)


def _twin(**kw):
    settings = dict(port=0, ws_port=0, licence_hash=LICENCE, base_resolution=32, fov_mm=64.0)
    return AccessiTwin(_flat, AccessiTwinSettings(**{**settings, **kw}))


@pytest.fixture
def twin():
    with _twin() as t:
        yield t


def _call(twin, call, body=None, method="POST", timeout=5.0):
    url = f"{twin.url}/SRC/v2/product/{call}"
    with requests.Session() as http:
        http.trust_env = False
        r = http.request(method, url, json=body or {}, timeout=timeout, verify=twin.cert_path)
    return r.json()


def _register(twin, **licence):
    lic = {**DEFAULT_LICENCE, "Hash": LICENCE, **licence}
    return _call(twin, "authorization/register", {"license": lic, "name": "test"})


def _raw(twin, head: bytes, body: bytes = b"", timeout=5.0) -> tuple[int, dict]:
    """One request written byte for byte over TLS: (status, JSON reply)."""
    ctx = ssl.create_default_context(cafile=str(twin.cert_path))
    with socket.create_connection(("127.0.0.1", twin.port), timeout=timeout) as raw:
        with ctx.wrap_socket(raw, server_hostname="127.0.0.1") as tls:
            tls.sendall(head + b"\r\n\r\n" + body)
            data = b""
            while chunk := tls.recv(65536):
                data += chunk
    header, _, reply = data.partition(b"\r\n\r\n")
    return int(header.split()[1]), json.loads(reply)


def _post(path: str, length: str | None, extra: str = "") -> bytes:
    lines = [f"POST /SRC/v2/product/{path} HTTP/1.1", "Host: 127.0.0.1"]
    lines += ["Content-Type: application/json"]
    if length is not None:
        lines.append(f"Content-Length: {length}")
    return ("\r\n".join(lines) + extra).encode()


def _is_active(twin, timeout=5.0):
    with requests.Session() as http:
        http.trust_env = False
        return http.get(
            f"{twin.url}/SRC/product/remote/getIsActive", timeout=timeout, verify=twin.cert_path
        ).json()


# ---------------------------------------------------------------------------- stalls


def test_idle_peers_and_half_open_handshakes_do_not_stall_the_rest_server(twin):
    idle = [socket.create_connection(("127.0.0.1", twin.port)) for _ in range(3)]
    half = socket.create_connection(("127.0.0.1", twin.port))
    half.sendall(b"\x16\x03\x01\x00\xff")  # a ClientHello's record header, then nothing
    try:
        for _ in range(3):
            t = time.monotonic()
            assert _is_active(twin, timeout=5.0)["value"] is True  # was: 3 of 3 timed out
            assert time.monotonic() - t < 5.0
    finally:
        for s in idle + [half]:
            s.close()


def test_close_ends_within_3_s_with_idle_peers_and_removes_the_certificate():
    t = _twin().start()
    peers = [socket.create_connection(("127.0.0.1", p)) for p in (t.port, t.port, t.ws_port)]
    try:
        cert = t.cert_path
        assert cert.exists()
        time.sleep(0.2)
        start = time.monotonic()
        t.close()
        assert time.monotonic() - start < 3.0
        assert not cert.exists() and not cert.parent.exists()
    finally:
        for p in peers:
            p.close()


def test_connections_beyond_the_limit_are_closed_and_the_server_goes_on():
    with _twin(max_connections=4, handshake_timeout_s=5.0) as t:
        held = [socket.create_connection(("127.0.0.1", t.port)) for _ in range(4)]
        try:
            time.sleep(0.3)
            extra = socket.create_connection(("127.0.0.1", t.port))
            extra.settimeout(5.0)
            assert extra.recv(1) == b""  # closed at accept
            extra.close()
        finally:
            for s in held:
                s.close()
        deadline = time.monotonic() + 5.0
        while True:  # the held ones' threads end as their peers go
            try:
                assert _is_active(t, timeout=2.0)["value"] is True
                break
            except requests.RequestException:
                assert time.monotonic() < deadline
        assert t._http.connections_refused >= 1


# ---------------------------------------------------------------------------- malformed


@pytest.mark.parametrize(
    ("length", "status", "match"),
    [
        ("abc", 400, "Content-Length 'abc'"),
        ("-5", 400, "Content-Length '-5'"),
        ("1e11", 400, "Content-Length '1e11'"),
        (str(10**11), 413, "at most 1048576"),
        (str(300 << 20), 413, "at most 1048576"),
    ],
)
def test_a_bad_or_huge_content_length_gets_an_error_reply_never_a_read(twin, length, status, match):
    code, reply = _raw(twin, _post("remote/getIsActive", length))  # no body is ever sent
    assert code == status and reply["result"]["success"] is False
    assert reply["result"]["error"] == "wrongValueFormat" and match in reply["result"]["reason"]
    assert _is_active(twin)["value"] is True


def test_a_body_over_the_cap_is_refused(twin):
    body = json.dumps({"pad": "x" * (2 << 20)}).encode()
    code, reply = _raw(twin, _post("remote/getIsActive", str(len(body))), b"")
    assert code == 413 and "the twin reads at most" in reply["result"]["reason"]
    assert _register(twin)["result"]["success"] is True


def _open_template(twin):
    sid = _register(twin)["sessionId"]
    _call(twin, "hostControl/requestControl", {"sessionId": sid})
    tid = next(t["id"] for t in twin.templates if t["isInteractive"])
    assert _call(twin, "templateModification/open", {"sessionId": sid, "id": tid})["result"][
        "success"
    ]
    return sid, tid


@pytest.mark.parametrize(
    ("call", "body", "match"),
    [
        ("authorization/register", b"\xff\xfe{\x00}", "not UTF-8"),
        ("authorization/register", b"[" * 100_000 + b"]" * 100_000, "nests too deep"),
        ("authorization/register", b"[1, 2]", "expected a JSON object"),
        ("authorization/register", b'{"license": ', "not JSON"),
        ("hostControl/getState", b'{"sessionId": ["a", "b"]}', "invalid sessionId"),
        ("parameter/standard/setBaseResolution", b'{"SID", "value": 1e400}', "not JSON"),
        ("parameter/standard/setBaseResolution", b'{"SID", "value": 64.5}', "whole number"),
        ("parameter/standard/setBaseResolution", b'{"SID", "value": ' + b"9" * 400 + b"}",
         "whole number"),
        ("parameter/standard/setSlicePositionPcs",
         b'{"SID", "value": {"sag": NaN, "cor": 0, "tra": 0}}', "not JSON"),
        ("parameter/standard/setSlicePositionPcs",
         b'{"SID", "value": {"sag": "x", "cor": 0, "tra": 0}}', "of numbers"),
        ("parameter/standard/setSlicePositionPcs",
         b'{"SID", "value": {"sag": 1e300, "cor": 0, "tra": 0}}', "finite numbers within"),
    ],
)
def test_every_malformed_request_gets_an_error_reply_and_the_next_is_served(
    twin, call, body, match
):
    sid, _ = _open_template(twin)
    body = body.replace(b'"SID"', f'"sessionId": "{sid}"'.encode())
    before = dict(twin.slice)
    code, reply = _raw(twin, _post(call, str(len(body))), body)
    assert code == 200 and reply["result"]["success"] is False, reply
    assert match in reply["result"]["reason"], reply["result"]["reason"]
    assert reply["result"]["error"] in ("wrongValueFormat", "clientNotRegistered")
    assert all(np.array_equal(before[k], twin.slice[k]) for k in before)  # nothing changed
    # the server goes on: the next good request is served
    good = _call(twin, "parameter/standard/setBaseResolution", {"sessionId": sid, "value": 32})
    assert good["result"]["success"] is True and good["valueSet"] == 32


def test_get_calls_take_the_session_in_the_query_as_the_guide_writes_them(twin):
    sid = _register(twin)["sessionId"]
    with requests.Session() as http:
        http.trust_env = False
        r = http.get(
            f"{twin.url}/SRC/v2/product/parameter/standard/getSlicePositionPcs",
            params={"sessionId": sid, "index": 0},
            timeout=5,
            verify=twin.cert_path,
        ).json()
    assert r["result"]["success"] and set(r["value"]) == {"sag", "cor", "tra"}


# ---------------------------------------------------------------------------- strict


@pytest.mark.parametrize(
    ("licence", "code"),
    [
        ({"Hash": ""}, "noLicenseProvided"),
        ({"Hash": "wrong"}, "licenseInvalid"),
        ({"Hash": LICENCE, "IsReadOptionAvailable": False, "IsExecuteOptionAvailable": False,
          "IsAdvancedOptionAvailable": False}, "licenseInvalid"),
    ],
)
def test_registration_without_the_licence_is_refused(twin, licence, code):
    reply = _register(twin, **licence)
    assert reply["result"]["success"] is False and reply["result"]["error"] == code
    assert twin.sessions == {}


def test_without_a_given_licence_the_twin_makes_a_fresh_one():
    a = AccessiTwin(_flat, AccessiTwinSettings(port=0, ws_port=0))
    b = AccessiTwin(_flat, AccessiTwinSettings(port=0, ws_port=0))
    assert len(a.licence_hash) >= 32 and a.licence_hash != b.licence_hash
    with pytest.raises(ValueError, match="licence_hash: expected a non-empty text"):
        AccessiTwin(_flat, AccessiTwinSettings(licence_hash=""))


def test_only_the_client_in_control_changes_the_plane_or_starts(twin):
    sid, tid = _open_template(twin)
    other = _register(twin)["sessionId"]
    for call, body in (
        ("parameter/standard/setSlicePositionPcs", {"value": {"sag": 1, "cor": 0, "tra": 0}}),
        ("templateExecution/start", {"id": tid}),
        ("templateModification/close", {}),
        ("hostControl/requestControl", {}),
    ):
        r = _call(twin, call, {"sessionId": other, **body})
        assert r["result"]["success"] is False, call
        assert r["result"]["error"] in ("requiresHostControl", "anotherClientInControl"), r
    assert twin.running_template is None and twin.open_template == tid


def test_who_may_stop_the_template(twin):
    sid, tid = _open_template(twin)
    assert _call(twin, "templateExecution/start", {"sessionId": sid, "id": tid})["result"][
        "success"
    ]
    reader = _register(twin, IsExecuteOptionAvailable=False, IsAdvancedOptionAvailable=False)
    assert reader["privilegeLevel"] == "read"
    r = _call(twin, "templateExecution/stop", {"sessionId": reader["sessionId"]})
    assert r["result"]["error"] == "clientPrivilegeInsufficient" and twin.running_template
    r = _call(twin, "templateExecution/stop", {"sessionId": "not-a-session"})
    assert r["result"]["error"] == "clientNotRegistered" and twin.running_template
    # the guide (2.7.6.2.5): any client with the execute privilege may stop, in control or not
    other = _register(twin)["sessionId"]
    assert _call(twin, "templateExecution/stop", {"sessionId": other})["result"]["success"]
    assert twin.running_template is None


def test_stop_in_control_only_when_so_configured():
    with _twin(stop_requires_control=True) as t:
        sid, tid = _open_template(t)
        _call(t, "templateExecution/start", {"sessionId": sid, "id": tid})
        other = _register(t)["sessionId"]
        r = _call(t, "templateExecution/stop", {"sessionId": other})
        assert r["result"]["error"] == "requiresHostControl" and t.running_template == tid
        assert _call(t, "templateExecution/stop", {"sessionId": sid})["result"]["success"]


# ---------------------------------------------------------------------------- complete


@pytest.mark.filterwarnings("ignore::urllib3.exceptions.InsecureRequestWarning")
def test_the_accessi_packages_own_flow_runs_to_an_image(twin):
    """What the public package's test script checks against Siemens' simulator, in order:
    every service it calls answers, and an image arrives without any slice being set."""
    accessi = pytest.importorskip("accessi")
    cfg = accessi.config
    saved = (cfg.ip_address, cfg.port, cfg.websocket_port, cfg.session_id)
    cfg.ip_address, cfg.port, cfg.websocket_port = "127.0.0.1", twin.port, twin.ws_port
    try:
        assert accessi.Remote.get_is_active().result.success
        assert accessi.Remote.get_version().value == "2.0"
        # register, check, deregister: no longer registered; register again
        assert accessi.Authorization.register(hash=LICENCE).result.success
        assert accessi.Authorization.get_is_registered().result.success
        assert accessi.Authorization.deregister().result.success
        assert accessi.Authorization.get_is_registered().result.success is False
        assert accessi.Authorization.register(hash=LICENCE).result.success
        # control: free to request, request, release, request again
        assert accessi.HostControl.get_state().value.canRequestControl is True
        assert accessi.HostControl.request_host_control().result.success
        assert accessi.HostControl.release_host_control().result.success
        assert accessi.HostControl.request_host_control().result.success
        # system information (the four calls the twin did not know)
        info = accessi.SystemInformation
        assert info.get_system_info().value.systemModel
        iso = info.get_isocenter_position()
        assert iso.isDefined is True and iso.value is not None
        assert info.get_handball_state().value in ("idle", "active")
        assert info.get_serial_number().value
        # the interactive template: open, start, remaining time, stop, close
        template = next(t for t in accessi.TemplateExecution.get_templates().value if t.isInteractive)
        assert accessi.TemplateExecution.get_state().value.canStart is True
        assert accessi.TemplateModification.open(template.id).result.success
        assert accessi.TemplateExecution.start(template.id).result.success
        left = accessi.TemplateExecution.get_remaining_measurement_time_in_seconds()
        assert left.isApplicable is True and left.value is not None
        assert accessi.TemplateExecution.stop().result.success
        assert accessi.TemplateModification.close().result.success
        assert accessi.TemplateModification.get_state().value.canOpen is True
        assert accessi.TemplateModification.open(template.id).result.success
        assert accessi.TemplateModification.close().result.success
        # parameters with the template open, then while it runs
        assert accessi.TemplateModification.open(template.id).result.success
        assert accessi.ParameterStandard.get_slice_thickness().value is not None
        assert accessi.ParameterStandard.set_slice_thickness(15).valueSet == 15
        assert accessi.TemplateExecution.start(template.id).result.success
        assert accessi.ParameterStandard.get_slice_position_dcs().result.success
        assert accessi.ParameterStandard.set_slice_position_dcs(x=0, y=0, z=10).valueSet.z == 10
        assert accessi.ParameterStandard.set_slice_thickness(15).valueSet == 15
        assert accessi.TemplateExecution.stop().result.success
        # images: raw 16 bit, the websocket, start, one image of the template's own slice
        assert accessi.Image.set_image_format("raw16bit").result.success

        async def one_image():
            async with await accessi.connect_websocket() as ws:
                assert accessi.Image.connect_to_default_web_socket().result.success
                assert accessi.TemplateExecution.start(template.id).result.success
                while True:
                    text = await asyncio.wait_for(ws.recv(), 5)
                    if '"imageStream"' in text:
                        return accessi.handle_websocket_message(text)

        service, request, response, _ = asyncio.run(one_image())
        image = response["value"]["image"]
        rows, cols = image["dimensions"]["rows"], image["dimensions"]["columns"]
        raw = np.frombuffer(base64.b64decode(image["data"]), dtype="<u2").reshape(rows, cols)
        assert raw.shape == (32, 32) and raw.max() == 500  # the flat phantom, 0.5 × 1000
        coords = image["coordinates"]
        assert set(coords) == {"mrSlicePcs", "dicomPcs", "mrSliceDcs", "dicomDcs"}
        assert coords["mrSlicePcs"]["position"]["tra"] == 10.0  # the position set above
        assert accessi.TemplateExecution.stop().result.success
        assert accessi.TemplateModification.close().result.success
        assert accessi.HostControl.release_host_control().result.success
        assert accessi.Authorization.deregister().result.success
    finally:
        cfg.ip_address, cfg.port, cfg.websocket_port, cfg.session_id = saved
    assert twin.sessions == {} and twin.control is None
