"""The bar of the robot's side (docs/robot-interface.md): third-party clients that no one here
wrote, pymodbus and asyncua from PyPI, trigger and read a measurement of a simulated truck
through `bedscan emulate` and `bedscan station`, using only the documented register map and
address space, and read the figures the HTTP API serves.

Run from anywhere with the `bedscan` command built: BEDSCAN_BIN (default target/debug/bedscan).
"""

import asyncio
import inspect
import json
import os
import subprocess
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from asyncua import Client, ua
from pymodbus.client import ModbusTcpClient

REPO = Path(__file__).resolve().parents[3]
BEDSCAN = Path(os.environ.get("BEDSCAN_BIN", REPO / "target" / "debug" / "bedscan"))
NAMESPACE = "urn:bedscan:station"

# CI builds it: there a missing command is a failure, not a skip.
pytestmark = pytest.mark.skipif(
    not BEDSCAN.is_file() and not os.environ.get("CI"),
    reason=f"{BEDSCAN} not built (cargo build -p bedscan, or set BEDSCAN_BIN)",
)


def started(args, expect, log):
    """Starts `bedscan ARGS`; returns the process and the lines of its stdout that start
    with each of `expect` (read until all are seen)."""
    proc = subprocess.Popen([str(BEDSCAN), *map(str, args)], stdout=subprocess.PIPE,
                            stderr=open(log, "w"), text=True)
    seen = {}
    deadline = time.monotonic() + 120
    while len(seen) < len(expect):
        line = proc.stdout.readline()
        if not line:
            proc.wait(timeout=10)
            raise AssertionError(f"{args[0]} ended ({proc.returncode}): {Path(log).read_text()}")
        for e in expect:
            if line.startswith(e):
                seen[e] = line.strip()
        assert time.monotonic() < deadline, f"{args[0]} printed {seen} only"
    return proc, seen


@pytest.fixture(scope="module")
def station(tmp_path_factory):
    """A simulated light truck served by the emulator, and a station with Modbus TCP, OPC UA
    (anonymous on both endpoints, user `robot` on the encrypted one) and HTTP on free ports
    of 127.0.0.1."""
    tmp = tmp_path_factory.mktemp("plc")
    sim = subprocess.run([str(BEDSCAN), "simulate", REPO / "pipelines/scenes/bay-light-truck.yaml",
                          "--out", tmp / "sim"], capture_output=True, text=True, timeout=600)
    assert sim.returncode == 0, sim.stderr
    truth = json.loads((tmp / "sim" / "truth.json").read_text())
    # The bay's true calibration, as the simulator knows it.
    world_from_rotation = np.array(truth["world_from_rotation"], dtype=float)
    rows = lambda m: "[" + ", ".join("[" + ", ".join(repr(float(x)) for x in r) + "]" for r in m) + "]"
    (tmp / "calibration.yaml").write_text(
        f"version: 1\nworld_from_rotation: {rows(world_from_rotation)}\n"
        f"rotation_from_world: {rows(np.linalg.inv(world_from_rotation))}\n"
        f"range_offset_m: {truth['sensor']['range_bias_m']!r}\n"
        f"range_offset_slope_m_per_deg: {truth['sensor']['range_bias_slope_m_per_deg']!r}\n")
    emulator, lines = started(["emulate", tmp / "sim" / "capture.cola", "--listen", "127.0.0.1:0",
                               "--speed", "20", "--loop"], ["listening on "], tmp / "emulator.log")
    scanner = lines["listening on "].split()[-1]
    (tmp / "station.yaml").write_text(f"""\
listen: 127.0.0.1:0
scanner: {{ address: "{scanner}", dialect: cola-a, retry_initial_s: 0.2, retry_max_s: 1 }}
calibration: calibration.yaml
trucks:
  light: {REPO}/pipelines/trucks/light.yaml
  heavy: {REPO}/pipelines/trucks/heavy.yaml
params:
  region_min: [-1.0, -0.5, -0.5]
  ticks_per_rev: {truth['encoder']['ticks_per_rev']}
  zero_ticks: {truth['encoder']['zero_ticks']}
sweep: {{ until_alpha_deg: 89.0, stall_timeout_s: 2.0, max_seconds: 120 }}
archive: archive
modbus: {{ listen: "127.0.0.1:0", unit_id: 1 }}
opcua:
  endpoint: opc.tcp://127.0.0.1:0
  anonymous: true
  users: {{ robot: {{ password_file: robot.pass }} }}
  security: [none, basic256sha256-sign-encrypt]
  trust_client_certs: true
""")
    (tmp / "robot.pass").write_text("correct horse\n")
    proc, lines = started(["station", tmp / "station.yaml"],
                          ["bedscan station: http://", "bedscan station: Modbus TCP on ",
                           "bedscan station: OPC UA on "], tmp / "station.log")
    try:
        http = lines["bedscan station: http://"].split()[2].rstrip("/")
        modbus = lines["bedscan station: Modbus TCP on "].split()[5]
        opcua = lines["bedscan station: OPC UA on "].split()[5]
        yield {"http": http, "modbus": modbus, "opcua": opcua, "truth": truth, "log": tmp / "station.log",
               "tmp": tmp}
    finally:
        for p in (proc, emulator):
            p.terminate()
            p.wait(timeout=60)
        assert proc.returncode == 0, (tmp / "station.log").read_text()


def get(station, path):
    with urllib.request.urlopen(station["http"] + path, timeout=30) as r:
        return json.loads(r.read())


def wait_http_final(station, mid):
    deadline = time.monotonic() + 600
    while True:
        r = get(station, f"/measurements/{mid}")
        if r["status"] in ("done", "failed"):
            return r
        assert time.monotonic() < deadline, r
        time.sleep(0.2)


# --- Modbus TCP: only the register map of docs/robot-interface.md ---------------------------

# Holding register addresses (0-based, as in the request).
TRUCK_TYPE, TRIGGER, TRIGGER_RESULT, TRIGGER_ACK, HEARTBEAT, STATE = 0, 1, 2, 3, 4, 5
MEASUREMENT_ID, ERROR_CODE, RESULT_VALID, RESULT_SEQUENCE, RESULT_ID = 6, 8, 10, 11, 12
CORNERS = {"a_mm": 14, "b_mm": 20, "c_mm": 26, "d_mm": 32}
LENGTH, WIDTH, HEIGHT, OMEGA, REPARK, SIGMA = 38, 40, 42, 44, 46, 47


def unit_kw(method):
    """pymodbus names the unit identifier `slave` before 3.10 and `device_id` after."""
    params = inspect.signature(method).parameters
    return "device_id" if "device_id" in params else "slave"


def read_all(client):
    kw = unit_kw(client.read_holding_registers)
    rr = client.read_holding_registers(0, count=63, **{kw: 1})
    assert not rr.isError(), rr
    return rr.registers


def u32(regs, at):
    return regs[at] << 16 | regs[at + 1]


def i32(regs, at):
    v = u32(regs, at)
    return v - (1 << 32) if v >= 1 << 31 else v


def test_pymodbus_triggers_and_reads_the_figures_of_the_http_api(station):
    host, port = station["modbus"].rsplit(":", 1)
    client = ModbusTcpClient(host, port=int(port), timeout=10)
    assert client.connect()
    try:
        regs = read_all(client)
        counter = (regs[TRIGGER_ACK] + 1) % 65536
        # Truck type numbers: the station's truck types alphabetically from 1 (heavy 1, light 2).
        kw = unit_kw(client.write_registers)
        wr = client.write_registers(TRUCK_TYPE, [2, counter], **{kw: 1})
        assert not wr.isError(), wr
        regs = read_all(client)
        assert regs[TRIGGER_ACK] == counter and regs[TRIGGER_RESULT] == 0, regs[:6]
        mid = u32(regs, MEASUREMENT_ID)
        deadline = time.monotonic() + 600
        while not (u32(regs, MEASUREMENT_ID) == mid and regs[STATE] >= 3):
            assert time.monotonic() < deadline, regs[:12]
            time.sleep(0.1)
            regs = read_all(client)
        assert regs[STATE] == 3, (regs[:12], get(station, f"/measurements/{mid}"))
        assert regs[RESULT_VALID] == 1 and u32(regs, RESULT_ID) == mid
        # Illegal data address for a read past the map: a proper exception, the link stays.
        kw = unit_kw(client.read_holding_registers)
        bad = client.read_holding_registers(60, count=10, **{kw: 1})
        assert bad.isError() and getattr(bad, "exception_code", None) == 2, bad
    finally:
        client.close()

    record = get(station, f"/measurements/{mid}")
    assert record["status"] == "done"
    m = record["measurement"]
    for key, at in CORNERS.items():
        got = [i32(regs, at + 2 * k) / 10 for k in range(3)]
        assert got == [round(v * 10) / 10 for v in m[key]], key
    for key, at, scale in [("length_mm", LENGTH, 10), ("width_mm", WIDTH, 10),
                           ("height_mm", HEIGHT, 10), ("omega_deg", OMEGA, 1000)]:
        assert i32(regs, at) == round(m[key] * scale), key
    assert regs[REPARK] == int(m["repark"])
    assert regs[SIGMA + 12] == min(round(m["sigma"]["length_mm"] * 10), 65535)
    # Corner A within a few mm of the simulator's truth.
    truth = station["truth"]["bed"]["figures"] if "figures" in station["truth"]["bed"] else station["truth"]["bed"]
    for k in range(3):
        assert abs(i32(regs, CORNERS["a_mm"] + 2 * k) / 10 - truth["a_mm"][k]) < 6


# --- OPC UA: only the address space of docs/robot-interface.md ------------------------------

async def opcua_measure(url):
    async with Client(url=url, timeout=30) as client:
        ns = await client.get_namespace_index(NAMESPACE)
        bedscan = await client.nodes.objects.get_child([f"{ns}:Bedscan"])
        node = lambda name: client.get_node(f"ns={ns};s={name}")
        trucks = await node("Bedscan.TruckTypes").read_value()
        assert "light" in trucks
        # An unknown truck type is refused with BadInvalidArgument.
        with pytest.raises(ua.UaStatusCodeError) as refused:
            await bedscan.call_method(f"{ns}:Measure", "no-such-truck")
        assert refused.value.code == ua.StatusCodes.BadInvalidArgument
        mid = await bedscan.call_method(f"{ns}:Measure", "light")
        deadline = time.monotonic() + 600
        while True:
            got_id, state = await client.read_values([node("Bedscan.MeasurementId"), node("Bedscan.State")])
            if got_id == mid and state in ("done", "failed"):
                break
            assert time.monotonic() < deadline, state
            await asyncio.sleep(0.1)
        names = ["Bedscan.Result.Valid", "Bedscan.Result.MeasurementId", "Bedscan.Result.A",
                 "Bedscan.Result.B", "Bedscan.Result.C", "Bedscan.Result.D", "Bedscan.Result.Length",
                 "Bedscan.Result.Width", "Bedscan.Result.Height", "Bedscan.Result.Omega",
                 "Bedscan.Result.Repark", "Bedscan.Result.SigmaLength"]
        # One Read request: one measurement's values, with their source timestamps.
        values = await client.uaclient.read_attributes([node(n).nodeid for n in names],
                                                       ua.AttributeIds.Value)
        result = {n.rsplit(".", 1)[1]: v.Value.Value for n, v in zip(names, values)}
        stamps = [v.SourceTimestamp for v in values[2:]]
        units = {n: await (await node(f"Bedscan.Result.{n}").get_child(["0:EngineeringUnits"])).read_value()
                 for n in ("A", "Length", "Omega")}
        health = await client.read_values([node("Bedscan.Health.ScannerState"),
                                           node("Bedscan.Health.CalibrationOk")])
        return mid, state, result, stamps, units, health


def test_asyncua_calls_measure_and_reads_the_figures_of_the_http_api(station):
    url = station["opcua"]
    mid, state, r, stamps, units, health = asyncio.run(opcua_measure(url))
    assert state == "done", get(station, f"/measurements/{mid}")
    record = get(station, f"/measurements/{mid}")
    m = record["measurement"]
    assert r["Valid"] is True and r["MeasurementId"] == mid
    # OPC UA carries the doubles whole: exactly the HTTP API's numbers.
    for name, key in [("A", "a_mm"), ("B", "b_mm"), ("C", "c_mm"), ("D", "d_mm")]:
        assert list(r[name]) == m[key], name
    for name, key in [("Length", "length_mm"), ("Width", "width_mm"), ("Height", "height_mm"),
                      ("Omega", "omega_deg")]:
        assert r[name] == m[key], name
    assert r["Repark"] == m["repark"]
    assert r["SigmaLength"] == m["sigma"]["length_mm"]
    published = record["times"]["published_unix_s"]
    for ts in stamps:
        assert ts is not None and abs(ts.timestamp() - published) < 1e-3, (ts, published)
    assert units["A"].DisplayName.Text == "mm" and units["A"].UnitId == 5066068
    assert units["Length"].DisplayName.Text == "mm"
    assert units["Omega"].DisplayName.Text == "deg" and units["Omega"].UnitId == 17476
    assert health[0] in ("connected", "streaming") and health[1] is True


async def opcua_login(url, tmp, password, security):
    """A session as user `robot`; on `security`, a client certificate made for it."""
    client = Client(url=url, timeout=30)
    client.set_user("robot")
    client.set_password(password)
    if security:
        from asyncua.crypto.cert_gen import setup_self_signed_certificate
        from cryptography.x509.oid import ExtendedKeyUsageOID
        key, cert = tmp / "plc-key.pem", tmp / "plc-cert.der"
        uri = "urn:bedscan:test:asyncua-plc"
        if not cert.exists():
            await setup_self_signed_certificate(key, cert, uri, "localhost",
                                                [ExtendedKeyUsageOID.CLIENT_AUTH], {"commonName": "test PLC"})
        client.application_uri = uri
        await client.set_security_string(f"Basic256Sha256,SignAndEncrypt,{cert},{key}")
    async with client:
        ns = await client.get_namespace_index(NAMESPACE)
        return await client.get_node(f"ns={ns};s=Bedscan.State").read_value()


def test_asyncua_logs_in_with_the_password_over_the_encrypted_endpoint_only(station):
    url, tmp = station["opcua"], station["tmp"]
    assert asyncio.run(opcua_login(url, tmp, "correct horse", True)) in (
        "none", "recording", "processing", "done", "failed")
    with pytest.raises(ua.UaStatusCodeError) as wrong:
        asyncio.run(opcua_login(url, tmp, "wrong", True))
    assert wrong.value.code == ua.StatusCodes.BadIdentityTokenRejected
    # The None endpoint offers no user name login: the password never travels in clear.
    with pytest.raises(ua.UaStatusCodeError) as clear:
        asyncio.run(opcua_login(url, tmp, "correct horse", False))
    assert clear.value.code == ua.StatusCodes.BadIdentityTokenRejected


def test_broken_clients_leave_the_station_up(station):
    import socket
    for addr in (station["modbus"], station["opcua"].removeprefix("opc.tcp://").split("/")[0]):
        host, port = addr.rsplit(":", 1)
        with socket.create_connection((host, int(port)), timeout=10) as s:
            s.sendall(b"\xff" * 300)
        with socket.create_connection((host, int(port)), timeout=10) as s:
            s.sendall(b"\x00\x01\x00\x00\x00\x06\x01")  # half a request, then gone
    assert get(station, "/health")["status"] in ("ok", "degraded")
