"""The start-up check's comparison (pipeline/executors/nodecheck.py), without a cluster: what a node sees is
compared with what the driver sees, and every difference is one readable line naming the path or version."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from pipeline.executors.nodecheck import differences, node_facts, package_version, source_digest


def test_the_same_view_has_no_difference(tmp_path: Path) -> None:
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "seq").mkdir()
    paths = [str(tmp_path / "data")]
    assert differences(node_facts(paths), node_facts(paths), {paths[0]: "dataset root"}) == []
    assert node_facts(paths).version == package_version() and len(source_digest()) == 16


def test_a_missing_or_other_folder_and_another_version_are_named(tmp_path: Path) -> None:
    data, run = tmp_path / "data", tmp_path / "run"
    (data / "seq").mkdir(parents=True)
    run.mkdir()
    (run / ".lock").write_text("123\n")
    roles = {str(data): "dataset root", str(run): "run directory"}
    driver = node_facts(list(roles))
    # What a node sees where the dataset is not mounted and the run directory is a local look-alike.
    (run / ".lock").write_text("456\n")
    (data / "seq").rmdir()
    data.rmdir()
    node = replace(node_facts(list(roles)), version="9.9.9")
    found = differences(driver, node, roles)
    assert found[0] == f"syncpose 9.9.9 is installed there, the driver runs {driver.version}"
    assert any(f"the dataset root {data} does not exist there" in line for line in found)
    assert any(f"the run directory {run} there is not the driver's" in line for line in found)
    other_code = replace(driver, source="0" * 16)
    assert "sources differ" in differences(driver, other_code, roles)[0]
