"""`export --format mesh`: a coloured PLY per sequence that Open3D reads back, a preview picture,
interpolated frames left out, voxel blocks capped, and meshes that agree when the poses agree."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

from manifests import column_to_matrices, matrices_to_column, read_manifest, to_table
from pipeline.layout import RunLayout
from stages.evaluate import umeyama_alignment
from stages.export import MeshConfig, join_frames_and_poses, poses_from_ground_truth
from stages.export.mesh import chamfer_distance, fusable, fuse_mesh, write_mesh
from tests.pipeline.helpers import cli
from tests.report.run_factory import LABEL, build_run

o3d = pytest.importorskip("open3d")


@pytest.fixture(scope="module")
def small_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    run, names = build_run(tmp_path_factory.mktemp("mesh"), count=1, evaluate=False)
    return run, names[0]


def with_poses(poses, mats: np.ndarray):  # noqa: ANN001, ANN201 - a POSES table with other matrices
    return to_table("poses", {**poses.to_pydict(), "world_from_cam": matrices_to_column(mats)})


def _tables(run: Path, name: str):  # noqa: ANN202
    layout = RunLayout(run)
    return read_manifest(layout.frames(name), "frames"), read_manifest(layout.poses(LABEL, name), "poses")


def test_voxel_size_must_be_positive() -> None:
    for bad in (0.0, -0.01, float("nan")):
        with pytest.raises(ValueError, match="voxel size must be a positive"):
            MeshConfig(voxel_size=bad)


def test_export_mesh_writes_a_ply_open3d_reads_back(small_run: tuple[Path, str]) -> None:
    run, name = small_run
    code, out = cli("export", "--run-dir", run, "--format", "mesh", "--voxel", "0.02")
    assert code == 0, out
    folder = run / "exports" / LABEL / "mesh"
    mesh = o3d.io.read_triangle_mesh(str(folder / f"{name}.ply"))
    assert len(mesh.vertices) > 1000 and len(mesh.triangles) > 1000 and mesh.has_vertex_colors()
    colours = np.asarray(mesh.vertex_colors)
    assert 0.0 <= colours.min() and colours.max() <= 1.0 and colours.std() > 0.02  # textured, not one grey
    preview = cv2.imread(str(folder / f"{name}_preview.png"))
    assert preview is not None and preview.shape[0] >= 640
    assert np.mean(preview.min(axis=2) < 240) > 0.1  # the surface covers a good part of the picture
    assert "2 interpolated left out" in out
    code, out = cli("export", "--run-dir", run, "--format", "mesh", "--voxel", "0.02")
    assert code == 0 and "export: 0 written, 1 skipped" in out  # resumable: nothing changed


def test_interpolated_frames_are_not_fused(small_run: tuple[Path, str]) -> None:
    run, name = small_run
    frames, poses = _tables(run, name)
    kinds = poses.column("pose_kind").to_pylist()
    posed = join_frames_and_poses(frames, poses)
    keep = fusable(posed, kinds)
    assert keep.tolist() == [k != "interpolated" for k in kinds] and not keep.all()
    # Throw the interpolated frames' poses 2 m away: the mesh must not change at all.
    mats, _ = column_to_matrices(poses.column("world_from_cam"))
    moved = mats.copy()
    moved[~keep, 2, 3] += 2.0
    far = with_poses(poses, moved)
    config = MeshConfig(voxel_size=0.03)
    a = write_mesh(frames, poses, run / "cmp_a", config)[0]
    b = write_mesh(frames, far, run / "cmp_b", config)[0]
    va = np.asarray(o3d.io.read_triangle_mesh(str(a)).vertices)
    vb = np.asarray(o3d.io.read_triangle_mesh(str(b)).vertices)
    assert va.shape == vb.shape  # vertex order follows the hash map: compare them sorted
    assert np.allclose(va[np.lexsort(va.T)], vb[np.lexsort(vb.T)])


def test_block_cap_bounds_the_grid(small_run: tuple[Path, str], caplog: pytest.LogCaptureFixture) -> None:
    run, name = small_run
    frames, poses = _tables(run, name)
    posed = join_frames_and_poses(frames, poses)
    keep = np.ones(len(posed), dtype=bool)
    free = fuse_mesh(posed, keep, MeshConfig(voxel_size=0.03))
    cap = int(free.blocks * 0.9)
    with caplog.at_level(logging.WARNING, logger="syncpose.export"):
        capped = fuse_mesh(posed, keep, MeshConfig(voxel_size=0.03, max_blocks=cap))
    assert free.frames_over_budget == 0 and free.frames_fused == len(posed)
    assert capped.blocks <= cap and capped.frames_over_budget > 0
    assert capped.frames_fused + capped.frames_over_budget == len(posed)
    assert "left out of the mesh" in caplog.text and "voxel blocks" in caplog.text
    none = fuse_mesh(posed, keep, MeshConfig(voxel_size=0.03, max_blocks=1))  # not even one frame fits
    assert none.frames_fused == 0 and len(none.mesh.triangles) == 0


def test_meshes_agree_when_poses_agree_and_differ_when_not(small_run: tuple[Path, str]) -> None:
    run, name = small_run
    frames, poses = _tables(run, name)
    gt = poses_from_ground_truth(frames)
    config = MeshConfig(voxel_size=0.02)
    reference = np.asarray(o3d.io.read_triangle_mesh(str(write_mesh(frames, gt, run / "gt_mesh", config)[0])).vertices)
    estimate = np.asarray(o3d.io.read_triangle_mesh(str(write_mesh(frames, poses, run / "est_mesh", config)[0])).vertices)
    assert chamfer_distance(reference, estimate) < 0.01  # the factory's poses are within 2 mm of the truth
    mats, _ = column_to_matrices(gt.column("world_from_cam"))
    mats = mats.copy()
    mats[:, :3, 3] += [0.0, 0.05, 0.05]  # 7 cm off everywhere
    shifted = with_poses(gt, mats)
    off = np.asarray(o3d.io.read_triangle_mesh(str(write_mesh(frames, shifted, run / "off_mesh", config)[0])).vertices)
    assert chamfer_distance(reference, off) > 0.015  # > the 1 cm bound (in-plane shifts hide part of it)


def test_chamfer_distance_is_symmetric_and_zero_on_itself() -> None:
    rng = np.random.default_rng(0)
    a = rng.uniform(size=(500, 3))
    assert chamfer_distance(a, a) == 0.0
    b = a + [0.01, 0.0, 0.0]
    assert chamfer_distance(a, b) == pytest.approx(chamfer_distance(b, a))
    assert 0.0 < chamfer_distance(a, b) <= 0.01 + 1e-12
    with pytest.raises(ValueError, match="empty"):
        chamfer_distance(a, a[:0])


@pytest.mark.slow
def test_demo_easy_meshes_from_gt_and_estimated_poses_agree_within_1cm(tmp_path: Path) -> None:
    """The demo's estimated poses (rootsift) fuse the same scene as its ground truth: Chamfer < 1 cm after
    the SE(3) alignment of the camera paths (the estimate's world is its first camera's)."""
    data, run = tmp_path / "demo", tmp_path / "run"
    code, out = cli("annotate", "--dataset", "demo", "--root", data, "--run-dir", run, "-s", "demo_easy",
                    "--until", "refine")
    assert code == 0, out
    for source in ("gt", "poses"):
        code, out = cli("export", "--run-dir", run, "--format", "mesh", "--source", source, "-s", "demo_easy")
        assert code == 0, out
    layout = RunLayout(run)
    frames = read_manifest(layout.frames("demo_easy"), "frames")
    poses = read_manifest(layout.poses(LABEL, "demo_easy"), "poses")
    gt, _ = column_to_matrices(frames.column("gt_world_from_cam"))
    est, _ = column_to_matrices(poses.column("world_from_cam"))
    align = umeyama_alignment(est[:, :3, 3], gt[:, :3, 3], with_scale=False)
    reference = np.asarray(o3d.io.read_triangle_mesh(str(run / "exports" / "gt" / "mesh" / "demo_easy.ply")).vertices)
    estimate = np.asarray(o3d.io.read_triangle_mesh(str(run / "exports" / LABEL / "mesh" / "demo_easy.ply")).vertices)
    assert len(reference) > 100_000 and len(estimate) > 100_000
    assert chamfer_distance(reference, align.apply(estimate)) < 0.01


def test_canonical_order_gives_one_byte_order_for_the_same_surface() -> None:
    """Open3D extracts voxel blocks in hash-map order (it differs between processes): the same surface with
    its vertices and triangles shuffled (and triangles rotated) comes out identical, orientation kept."""
    import open3d as o3d

    from stages.export.mesh import canonical_order

    rng = np.random.default_rng(0)
    mesh = o3d.geometry.TriangleMesh.create_sphere(0.5, 10)
    mesh.vertex_colors = o3d.utility.Vector3dVector(rng.random((len(mesh.vertices), 3)))
    perm = rng.permutation(len(mesh.vertices))
    inverse = np.argsort(perm)
    shuffled_tris = inverse[np.asarray(mesh.triangles)][rng.permutation(len(mesh.triangles))][:, [1, 2, 0]]
    shuffled = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(mesh.vertices)[perm]),
                                         o3d.utility.Vector3iVector(shuffled_tris))
    shuffled.vertex_colors = o3d.utility.Vector3dVector(np.asarray(mesh.vertex_colors)[perm])
    a, b = canonical_order(mesh), canonical_order(shuffled)
    assert np.array_equal(np.asarray(a.vertices), np.asarray(b.vertices))
    assert np.array_equal(np.asarray(a.triangles), np.asarray(b.triangles))
    assert np.array_equal(np.asarray(a.vertex_colors), np.asarray(b.vertex_colors))
    a.compute_triangle_normals()
    mesh.compute_triangle_normals()
    assert np.allclose(np.sort(np.asarray(a.triangle_normals), 0), np.sort(np.asarray(mesh.triangle_normals), 0))
