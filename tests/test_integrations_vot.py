"""``fusion-adapter vot``: a TraX tracker driven by vot-trax's client (initialise, frames, quit), TraX errors for
requests it cannot serve or parse (never a hang), and, where the VOT toolkit imports, a toolkit run on a local
workspace."""

from __future__ import annotations

import importlib.util
import os
import select
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("trax", reason="vot-trax is not installed (pip install 'fusion-adapter[vot]')")

import trax  # noqa: E402
from trax.client import Client  # noqa: E402
from trax.image import FileImage  # noqa: E402
from trax.region import Rectangle  # noqa: E402

import fusion_adapter as fa  # noqa: E402
from fusion_adapter.cli import main  # noqa: E402
from fusion_adapter.integrations import fused_for_tracking  # noqa: E402
from fusion_adapter.integrations.vot import TraxSessionError, serve  # noqa: E402
from tests.helpers import save_tiny_fused_adapter  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
TIMEOUT = 60  # seconds for anything that waits on the other side of a session; a hang fails, it never blocks


def _command_env() -> dict[str, str]:
    """The environment of a tracker process: this checkout importable, one thread (a busy 2-core machine)."""
    path = os.pathsep.join(p for p in (str(REPO / "src"), os.environ.get("PYTHONPATH")) if p)
    return {**os.environ, "PYTHONPATH": path, "OMP_NUM_THREADS": "1"}


@pytest.fixture(scope="module")
def adapter_dir(tmp_path_factory) -> Path:
    return save_tiny_fused_adapter(tmp_path_factory.mktemp("vot") / "adapter")


@pytest.fixture(scope="module")
def beaker(synthetic_tiny) -> fa.data.TrackingSequence:
    return fa.data.load_totb(synthetic_tiny)["Beaker_1"]


def _client(stream: tuple[int, int], log: list[str]) -> Client:
    return Client(stream=stream, timeout=TIMEOUT, log=log.append)


def _rectangle(box) -> Rectangle:
    return Rectangle.create(*(float(v) for v in box))


def test_vot_command_serves_the_fused_trackers_rectangles_and_confidence_over_trax(adapter_dir, beaker):
    command = [sys.executable, "-m", "fusion_adapter.cli", "vot", "--adapter", str(adapter_dir), "--pretrained"]
    process = subprocess.Popen(
        command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=_command_env(), bufsize=0
    )
    log: list[str] = []
    try:
        client = _client((process.stdin.fileno(), process.stdout.fileno()), log)  # as the VOT toolkit starts it
        identity = fa.load_adapter(adapter_dir)[1].adapter_sha256
        assert client.tracker_name == f"tomp_tiny-{adapter_dir.parent.name}-{identity[:8]}" and client.channels == ["color"]
        assert client.region_formats == ["rectangle"] and client.get("adapter") == str(adapter_dir.resolve())
        frames = [str(p) for p in beaker.frames.paths]
        objects, _ = client.initialize({"color": FileImage.create(frames[0])}, [(_rectangle(beaker.init_box), {})], {})
        served = [(objects[0][0].bounds(), float(objects[0][1]["confidence"]))]
        for frame in frames[1:]:
            objects, _ = client.frame({"color": FileImage.create(frame)}, {}, [])
            assert len(objects) == 1
            served.append((objects[0][0].bounds(), float(objects[0][1]["confidence"])))
        client.quit()
        _, err = process.communicate(timeout=TIMEOUT)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert process.returncode == 0, err.decode()
    assert f"done: {len(frames) - 1} frame(s) tracked" in err.decode()

    reference = fused_for_tracking(adapter_dir, pretrained=True).online_tracker()  # the same tracker, in process
    reference.initialize(beaker.frame(0), beaker.init_box)
    expected = [(beaker.init_box, 1.0)] + [reference.track(beaker.frame(i)) for i in range(1, len(beaker))]
    for (box, confidence), (want_box, want_score) in zip(served, expected):
        assert np.allclose(box, want_box, atol=1e-3)  # TraX carries rectangles as C floats
        assert confidence == pytest.approx(float(want_score), rel=1e-6, abs=1e-7)


class _Still:
    """A tracker that stays where it started, with a fixed confidence."""

    def initialize(self, image, box):
        self.box = box

    def track(self, image):
        return self.box, 0.5


class _Broken(_Still):
    """A tracker that fails on its first frame, as a real one may (a CUDA error, a bug)."""

    def track(self, image):
        raise RuntimeError("out of memory")


class _Session:
    """serve() in a thread of this process, on pipes handed over through TRAX_IN / TRAX_OUT."""

    def __init__(self, tracker, monkeypatch, **serve_options) -> None:
        self.server_in, self.client_out = os.pipe()
        self.client_in, self.server_out = os.pipe()
        monkeypatch.setenv("TRAX_IN", str(self.server_in))
        monkeypatch.setenv("TRAX_OUT", str(self.server_out))
        self.result: dict[str, object] = {}
        self.serve_options = serve_options
        self.thread = threading.Thread(target=self._run, args=(tracker,), daemon=True)
        self.thread.start()

    def _run(self, tracker) -> None:
        try:
            self.result["frames"] = serve(tracker, name="still", **self.serve_options)
        except Exception as exc:  # noqa: BLE001 (the test inspects what the server raised)
            self.result["error"] = exc

    def finished(self) -> dict[str, object]:
        self.thread.join(TIMEOUT)
        assert not self.thread.is_alive(), "the TraX server hangs"
        return self.result

    def read_line(self) -> bytes:
        """One line the server wrote (raw), waiting at most TIMEOUT."""
        line = b""
        while not line.endswith(b"\n"):
            ready, _, _ = select.select([self.client_in], [], [], TIMEOUT)
            assert ready, f"no reply from the TraX server within {TIMEOUT} s"
            chunk = os.read(self.client_in, 1)
            assert chunk, "the TraX server closed its stream"
            line += chunk
        return line

    def close(self) -> None:
        for fd in (self.server_in, self.client_out, self.client_in, self.server_out):
            try:
                os.close(fd)
            except OSError:
                pass


def test_requests_the_tracker_cannot_serve_end_the_session_with_a_trax_error(beaker, tmp_path, monkeypatch):
    frame = str(beaker.frames.paths[0])
    cases = [
        ("no area", lambda c: c.initialize({"color": FileImage.create(frame)}, [(_rectangle((5, 5, 0, 8)), {})], {})),
        ("cannot read frame", lambda c: c.initialize(
            {"color": FileImage.create(str(tmp_path / "missing.jpg"))}, [(_rectangle((5, 5, 8, 8)), {})], {})),
    ]  # fmt: skip
    for reason, request in cases:
        session = _Session(_Still(), monkeypatch)
        try:
            client = _client((session.client_out, session.client_in), [])
            with pytest.raises(trax.TraxException, match=f"Server terminated the session: .*{reason}"):
                request(client)
            error = session.finished()["error"]
            assert isinstance(error, TraxSessionError) and reason in str(error)
        finally:
            session.close()

    session = _Session(_Still(), monkeypatch)  # a good session first, then a frame that cannot be read
    try:
        client = _client((session.client_out, session.client_in), [])
        objects, _ = client.initialize({"color": FileImage.create(frame)}, [(_rectangle((5, 6, 7, 8)), {})], {})
        assert objects[0][0].bounds() == (5.0, 6.0, 7.0, 8.0) and objects[0][1]["confidence"] == "1.0"
        objects, _ = client.frame({"color": FileImage.create(frame)}, {}, [])
        assert objects[0][1]["confidence"] == "0.5"
        with pytest.raises(trax.TraxException, match="cannot read frame"):
            client.frame({"color": FileImage.create(str(tmp_path / "gone.jpg"))}, {}, [])
        assert isinstance(session.finished()["error"], TraxSessionError)
    finally:
        session.close()

    session = _Session(_Broken(), monkeypatch)  # a fault of the tracker itself reaches the client as its reason
    try:
        client = _client((session.client_out, session.client_in), [])
        client.initialize({"color": FileImage.create(frame)}, [(_rectangle((5, 6, 7, 8)), {})], {})
        with pytest.raises(trax.TraxException, match="the tracker failed: RuntimeError: out of memory"):
            client.frame({"color": FileImage.create(frame)}, {}, [])
        assert isinstance(session.finished()["error"], RuntimeError)
    finally:
        session.close()


def test_a_malformed_message_gets_a_trax_error_and_lines_that_are_no_message_are_skipped(monkeypatch):
    session = _Session(_Still(), monkeypatch)
    try:
        assert session.read_line().startswith(b"@@TRAX:hello ")
        os.write(session.client_out, b'@@TRAX:initialize "file:///nowhere.jpg" "not-a-region"\n')
        reply = session.read_line()
        assert reply.startswith(b'@@TRAX:quit "trax.reason=malformed request')
        error = session.finished()["error"]
        assert isinstance(error, TraxSessionError) and "could not be parsed" in str(error)
    finally:
        session.close()

    session = _Session(_Still(), monkeypatch)  # TraX skips lines that are no message (a tracker's prints), then quits
    try:
        assert session.read_line().startswith(b"@@TRAX:hello ")
        os.write(session.client_out, b"some output that is no TraX message\n@@TRAX:quit \n")
        assert session.finished() == {"frames": 0}
    finally:
        session.close()


def test_a_client_that_goes_away_is_reported_as_gone_not_as_a_malformed_request(monkeypatch):
    """Regression: a TraX client that disconnected (the toolkit killed, its pipe closed) was reported as a malformed
    request."""
    session = _Session(_Still(), monkeypatch)
    try:
        assert session.read_line().startswith(b"@@TRAX:hello ")
        os.close(session.client_out)  # the client's end closes without a quit
        error = session.finished()["error"]
        assert isinstance(error, TraxSessionError) and "closed the connection after 0 frame(s)" in str(error)
        assert "could not be parsed" not in str(error)
    finally:
        session.close()


def test_vot_command_refuses_channels_it_cannot_serve(tmp_path, capsys):
    refused = [("color,depth,ir", "two second sensors"), ("thermal", "unknown TraX channel"),
               ("ir", "--channels color")]
    for channels, message in refused:
        with pytest.raises(SystemExit) as stopped:
            main(["vot", "--adapter", str(tmp_path), "--channels", channels])
        assert stopped.value.code == 2
        assert message in capsys.readouterr().err


class _StillRGBD(_Still):
    """A tracker whose side branches read one aux channel: it keeps the frames it was given."""

    aux_channels = 1

    def initialize(self, image, box):
        self.frames = [image]
        super().initialize(image, box)

    def track(self, image):
        self.frames.append(image)
        return super().track(image)


def test_rgbd_sessions_stack_the_depth_channel_as_the_readers_do(tmp_path, monkeypatch):
    import cv2

    from fusion_adapter.data.multimodal import DepthPreprocessing, prepare_depth

    colour, depth_mm = tmp_path / "00000001.jpg", tmp_path / "00000001.png"
    cv2.imwrite(str(colour), np.full((24, 32, 3), 90, np.uint8))
    depth = np.full((24, 32), 3000, np.uint16)
    depth[8:16, 10:20] = 1200
    cv2.imwrite(str(depth_mm), depth)
    tracker = _StillRGBD()
    session = _Session(tracker, monkeypatch, channels=("color", "depth"))
    try:
        client = _client((session.client_out, session.client_in), [])
        assert client.channels == ["color", "depth"]
        images = {"color": FileImage.create(str(colour)), "depth": FileImage.create(str(depth_mm))}
        client.initialize(images, [(_rectangle((10, 8, 10, 8)), {})], {})
        client.frame(images, {}, [])
        small = tmp_path / "small.png"
        cv2.imwrite(str(small), depth[:12, :16])
        with pytest.raises(trax.TraxException, match="depth image is 16x12 but the color image 32x24"):
            client.frame({"color": FileImage.create(str(colour)), "depth": FileImage.create(str(small))}, {}, [])
        assert isinstance(session.finished()["error"], TraxSessionError)
    finally:
        session.close()
    assert [f.shape for f in tracker.frames] == [(24, 32, 4), (24, 32, 4)]
    np.testing.assert_array_equal(tracker.frames[1][:, :, 3:], prepare_depth(depth, DepthPreprocessing()))
    with pytest.raises(fa.FusionAdapterError, match="read 1 aux channel.*--channels color,depth"):
        serve(_StillRGBD(), name="still")
    with pytest.raises(fa.FusionAdapterError, match="read RGB only"):
        serve(_Still(), channels=("color", "ir"), name="still")
    with pytest.raises(fa.FusionAdapterError, match="3 channel.*--depth-form"):
        serve(_StillRGBD(), channels=("color", "depth"), aux=DepthPreprocessing(form="jet"), name="still")


def test_ir_sessions_read_sixteen_bit_infrared_at_full_depth_as_the_readers_do(tmp_path, monkeypatch):
    import cv2
    from trax.image import BufferImage

    colour, infrared = tmp_path / "00000001.jpg", tmp_path / "00000001.png"
    cv2.imwrite(str(colour), np.full((24, 32, 3), 90, np.uint8))
    raw = np.full((24, 32), 1000, np.uint16)
    raw[8:16, 10:20] = 3815  # a warm target; 8-bit decoding would make it 14
    cv2.imwrite(str(infrared), raw)
    expected = np.where(raw > 1000, 255, 0).astype(np.uint8)[..., None]  # lo..hi of the frame -> 0..255
    tracker = _StillRGBD()
    session = _Session(tracker, monkeypatch, channels=("color", "ir"))
    try:
        client = _client((session.client_out, session.client_in), [])
        images = {"color": FileImage.create(str(colour)), "ir": FileImage.create(str(infrared))}
        client.initialize(images, [(_rectangle((10, 8, 10, 8)), {})], {})
        client.frame({**images, "ir": BufferImage.create(infrared.read_bytes())}, {}, [])  # an encoded PNG
        client.quit()
        assert session.finished() == {"frames": 1}
    finally:
        session.close()
    assert [f.shape for f in tracker.frames] == [(24, 32, 4)] * 2
    for frame in tracker.frames:
        np.testing.assert_array_equal(frame[:, :, 3:], expected)


@pytest.mark.skipif(
    importlib.util.find_spec("vot") is None,
    reason="the VOT toolkit is not installed (pip install 'fusion-adapter[vot-toolkit]', or vot-toolkit==0.9.0 with "
    "attributee<0.1.10)",
)
def test_vot_toolkit_evaluates_the_command_on_a_local_workspace(adapter_dir, beaker, tmp_path):
    workspace = tmp_path / "workspace"
    sequence = workspace / "sequences" / "beaker"
    (sequence / "color").mkdir(parents=True)
    for index, frame in enumerate(beaker.frames.paths, start=1):
        shutil.copy(frame, sequence / "color" / f"{index:08d}.jpg")
    np.savetxt(sequence / "groundtruth.txt", beaker.gt_boxes, fmt="%g", delimiter=",")
    (sequence / "sequence").write_text("channels.color=color/%08d.jpg\nfps=30\n")
    (workspace / "sequences" / "list.txt").write_text("beaker\n")
    (workspace / "stack.yaml").write_text(
        "title: fusion-adapter long-term check\nexperiments:\n  longterm:\n    type: unsupervised\n"
        "    repetitions: 1\n    analyses:\n      - type: average_tpr\n        name: average_tpr\n"
    )
    (workspace / "config.yaml").write_text("stack: stack.yaml\nregistry:\n  - ./trackers.ini\n")
    (workspace / "trackers.ini").write_text(
        f"[fused]\nlabel = tomp_tiny + adapter\nprotocol = trax\n"
        f"command = {sys.executable} -m fusion_adapter.cli vot --adapter {adapter_dir} --pretrained\n"
        "env_OMP_NUM_THREADS = 1\n"
    )
    done = subprocess.run(
        [sys.executable, "-m", "vot", "evaluate", "--workspace", str(workspace), "fused"],
        cwd=workspace, env=_command_env(), capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert "Evaluation concluded successfuly" in done.stdout + done.stderr, done.stdout + done.stderr
    confidence = workspace / "results" / "fused" / "longterm" / "beaker" / "beaker_001_confidence.value"
    served = [float(line) for line in confidence.read_text().split()]
    reference = fused_for_tracking(adapter_dir, pretrained=True).online_tracker()
    reference.initialize(beaker.frame(0), beaker.init_box)
    expected = [1.0] + [float(reference.track(beaker.frame(i))[1]) for i in range(1, len(beaker))]
    assert served == pytest.approx(expected, rel=1e-6, abs=1e-7)


def test_vot_command_builds_the_fused_tracker_in_the_precision_asked_for(tmp_path, monkeypatch):
    asked: dict[str, object] = {}

    class Stop(Exception):
        pass

    def fake(directory, **options):
        asked.update(options)
        raise Stop

    monkeypatch.setattr("fusion_adapter.integrations.fused_for_tracking", fake)
    monkeypatch.setattr("fusion_adapter.integrations.vot.protect_protocol_stream", lambda: None)
    with pytest.raises(Stop):
        main(["vot", "--adapter", str(tmp_path), "--pretrained", "--precision", "bf16", "--autocast-tracker"])
    assert asked["precision"] == "bf16" and asked["autocast_tracker"] is True and asked["pretrained"] is True
