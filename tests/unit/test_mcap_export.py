"""sim.analysis.mcap_export on a real (short) run: the file reads back with the mcap library
and holds the Foxglove channels and schemas, one message per step or substep, at simulated times."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from sim.analysis.mcap_export import TOPIC_METRICS, TOPIC_SCENE, TOPIC_TF, export_mcap, main

PAPER = Path(__file__).resolve().parents[2] / "config" / "paper.toml"




@pytest.fixture(scope="module")
def exported(run_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return export_mcap(run_dir, tmp_path_factory.mktemp("mcap") / "run.mcap")


@pytest.fixture(scope="module")
def record(run_dir: Path) -> dict[str, np.ndarray]:
    with np.load(run_dir / "record.npz") as z:
        return {k: z[k] for k in z.files}


def _messages(path: Path) -> dict[str, list]:
    out: dict[str, list] = {}
    with path.open("rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=True):
            out.setdefault(channel.topic, []).append(message)
    return out


def test_channels_schemas_and_counts(exported: Path, record: dict[str, np.ndarray]) -> None:
    S = record["solve_ms"].shape[0]
    K = record["fine_t"].shape[0]
    assert int(record["substeps"]) * S + 1 == K
    with exported.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    chans = {c.topic: c for c in summary.channels.values()}
    assert set(chans) == {TOPIC_SCENE, TOPIC_TF, TOPIC_METRICS}
    schema = {t: summary.schemas[c.schema_id] for t, c in chans.items()}
    assert schema[TOPIC_SCENE].name == "foxglove.SceneUpdate"
    assert schema[TOPIC_TF].name == "foxglove.FrameTransforms"
    assert schema[TOPIC_SCENE].encoding == schema[TOPIC_TF].encoding == "protobuf"
    assert chans[TOPIC_SCENE].message_encoding == "protobuf"
    assert (schema[TOPIC_METRICS].name, schema[TOPIC_METRICS].encoding) == (
        "rdv.StepMetrics", "jsonschema")
    assert "hc_margin_m" in json.loads(schema[TOPIC_METRICS].data)["properties"]
    counts = {summary.channels[cid].topic: n
              for cid, n in summary.statistics.channel_message_counts.items()}
    assert counts == {TOPIC_SCENE: S + 1, TOPIC_TF: K, TOPIC_METRICS: S}
    assert summary.statistics.message_start_time == 0
    assert summary.statistics.message_end_time == round(float(record["fine_t"][-1]) * 1e9)
    assert {a.name for a in summary.attachment_indexes} == {"config.json", "metrics.json"}


def test_times_are_simulated_time(exported: Path, record: dict[str, np.ndarray]) -> None:
    msgs = _messages(exported)
    tf_times = [m.log_time for m in msgs[TOPIC_TF]]
    assert tf_times == [round(float(t) * 1e9) for t in record["fine_t"]]
    assert [m.log_time for m in msgs[TOPIC_SCENE]] == [round(float(t) * 1e9)
                                                     for t in record["t"]]


def test_scene_and_frames_name_every_object(exported: Path,
                                            record: dict[str, np.ndarray]) -> None:
    msgs = _messages(exported)
    names = [str(n) for n in record["names"]]
    # protobuf keeps strings as UTF-8 bytes: the entity ids and frame names are readable
    first_scene = msgs[TOPIC_SCENE][0].data
    for ent in (b"boat", b"platform", b"funnel", *(f"vehicle/{n}".encode() for n in names),
                *(f"plan/{n}".encode() for n in names), *(f"path/{n}".encode() for n in names)):
        assert ent in first_scene, ent
    first_tf = msgs[TOPIC_TF][0].data
    for frame in (b"world", b"boat", b"platform", *(n.encode() for n in names)):
        assert frame in first_tf, frame
    # each follower's path so far grows with the run
    sizes = [len(m.data) for m in msgs[TOPIC_SCENE]]
    assert sizes[-1] > sizes[len(sizes) // 2] > sizes[0]


def test_metrics_channel_carries_the_run_metrics(exported: Path, run_dir: Path,
                                                 record: dict[str, np.ndarray]) -> None:
    metrics = json.loads((run_dir / "metrics.json").read_text())
    steps = [json.loads(m.data) for m in _messages(exported)[TOPIC_METRICS]]
    assert [s["step"] for s in steps] == list(range(record["solve_ms"].shape[0]))
    assert min(s["min_pair_distance_m"] for s in steps) == pytest.approx(
        metrics["min_pair_distance_m"], abs=1e-9)
    assert min(min(s["hc_margin_m"].values()) for s in steps) == pytest.approx(
        metrics["min_hc"], abs=1e-9)
    assert len(steps[0]["pair_distance_m"]) == 15
    s5 = steps[5]
    for i, n in enumerate(str(v) for v in record["names"]):
        want = record["solve_ms"][5, i]
        assert s5["solve_ms"][n] == (None if np.isnan(want) else pytest.approx(want))
        cpu = record["solve_cpu_ms"][5, i]
        assert s5["solve_cpu_ms"][n] == (None if np.isnan(cpu) else pytest.approx(cpu))
        assert s5["mode"][n] == record["modes"][5, i]
    assert steps[-1]["landed"] == int(record["landed"][-1].sum())


def test_main_writes_into_the_run_by_default(run_dir: Path, tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "x.mcap"
    assert main(argparse.Namespace(dir=str(run_dir), out=str(out))) == 0
    assert out.stat().st_size > 0 and str(out) in capsys.readouterr().out
    assert main(argparse.Namespace(dir=str(tmp_path), out=None)) == 2
    assert "metrics.json is missing" in capsys.readouterr().err
