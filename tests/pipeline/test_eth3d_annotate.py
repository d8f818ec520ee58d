"""`annotate --dataset eth3d` downloads what is missing (from a local server), then ingests it."""

from __future__ import annotations

from pathlib import Path

from manifests import read_manifest
from tests.ingest.fake_eth3d import write_eth3d_sequence
from tests.ingest.local_server import ServerState, closed_port, publish_sequence, serve

from .helpers import cli


def test_annotate_eth3d_downloads_then_ingests_and_resumes(tmp_path: Path) -> None:
    source, data, run = tmp_path / "server", tmp_path / "data", tmp_path / "run"
    state = ServerState()
    for name in ("plant_1", "table_3"):
        publish_sequence(state, write_eth3d_sequence(source, name, num_frames=4), name)
    state.files["/dataset_list_training.txt"] = b"plant_1\ntable_3\nmissing_9\n"
    with serve(state) as url:
        code, out = cli("annotate", "--dataset", "eth3d", "--root", data, "--run-dir", run, "--base-url", url,
                        "--no-finetune")
    assert code == 1, out  # missing_9 is listed but has no archives: it fails, the others are ingested
    rows = {r["name"]: r for r in read_manifest(run / "manifests" / "sequences.parquet", "sequences").to_pylist()}
    assert rows["plant_1"]["status"] == rows["table_3"]["status"] == "ok"
    assert rows["plant_1"]["split"] == "train"
    assert rows["missing_9"]["status"] == "failed" and "download failed" in rows["missing_9"]["error"]
    assert "missing_9_mono.zip" in rows["missing_9"]["error"]
    assert "features: 2 written" in out and "refine: 2 written" in out  # the estimator runs on what was ingested
    # Naming the sequence whose download fails still ingests the other one.
    with serve(state) as url:
        code, out = cli("ingest", "--dataset", "eth3d", "--root", data, "--run-dir", run, "--base-url", url,
                        "--sequences", "plant_1,missing_9")
    assert code == 1 and "ingest: 0 written, 1 skipped, 1 failed" in out, out
    # Offline now: the finished sequences need no network, and nothing is redone.
    code, out = cli("annotate", "--dataset", "eth3d", "--root", data, "--run-dir", run,
                    "--base-url", f"http://127.0.0.1:{closed_port()}", "--sequences", "plant_1,table_3")
    assert code == 0, out
    assert "ingest: 0 written, 2 skipped, 0 failed" in out


def test_unreachable_server_is_a_clear_error(tmp_path: Path) -> None:
    url = f"http://127.0.0.1:{closed_port()}"
    code, out = cli("ingest", "--dataset", "eth3d", "--root", tmp_path / "data", "--run-dir", tmp_path / "run",
                    "--base-url", url)
    assert code == 2
    assert f"cannot reach {url}/dataset_list_training.txt" in out and "--base-url" in out
