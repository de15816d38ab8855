"""The vehicle-side SDK and CLI work without torch, zarr or the data stack (what `priormap[client]` has)."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

from priormap_client import MapTileClient
from priormap_maptile.synthetic import synthetic_traversal
from tests.support.procs import maptile_process

BLOCKER = textwrap.dedent(
    """
    import sys

    HEAVY = {"torch", "zarr", "av2", "pandas", "pyarrow", "fastapi", "uvicorn", "spconv", "transformers",
             "s3fs"}

    class Blocker:
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in HEAVY:
                raise ImportError(f"{name} is not installed on a vehicle")
            return None

    sys.meta_path.insert(0, Blocker())
    """
)


def _run(code: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", BLOCKER + textwrap.dedent(code)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )


def test_sdk_imports_without_heavy_dependencies():
    done = _run(
        """
        import priormap_client, priormap_client.perception, priormap_client.jobs
        from priormap_apps.cli.main import build_parser
        build_parser()
        print("ok")
        """
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "ok"


def test_blocker_really_blocks():
    done = _run("import torch")
    assert done.returncode != 0 and "not installed on a vehicle" in done.stderr


def test_cli_patch_and_local_tile_cache_without_heavy_dependencies(tmp_path):
    with maptile_process(tmp_path / "map.zarr", tmp_path, zenoh=False) as mp:
        with MapTileClient(mp.grpc_target) as client:
            meta, layers = synthetic_traversal(0, city="PIT", points_per_tile=200)
            client.ingest_traversal(meta, layers)
        done = _run(
            f"""
            import json, numpy as np
            from priormap_apps.cli.main import main
            from priormap.geometry import SE3
            from priormap.retrieval import PatchQuery
            from priormap_client import MapTileClient, TileCache
            code = main(["patch", "--maptile", "{mp.grpc_target}", "--city", "PIT", "--x", "3", "--y", "4",
                         "--range", "30", "--json"])
            with MapTileClient("{mp.grpc_target}") as c:
                cache = TileCache(c, "PIT", descriptor_dim=64)
                pose = SE3.from_yaw(0.2, np.array([3.0, 4.0, 0.0]))
                cache.update(pose, 40.0)
                local = cache.patch(PatchQuery(city="PIT", city_T_ego=pose, range_m=30.0))
            print(json.dumps({{"code": code, "local": local.point_count}}))
            """
        )
    assert done.returncode == 0, done.stderr
    lines = done.stdout.strip().splitlines()
    remote, local = json.loads(lines[0]), json.loads(lines[-1])
    assert local["code"] == 0 and remote["points"] == local["local"] > 0
