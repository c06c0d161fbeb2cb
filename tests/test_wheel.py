"""The built wheel installs into a fresh venv and registers every id from there."""
import os
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_wheel_installs_and_registers_every_id(tmp_path):
    dist = tmp_path / "dist"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                    "-w", str(dist), str(ROOT)], check=True)
    (wheel,) = dist.glob("umiable_bench-*.whl")
    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=True)
    py = env_dir / "bin" / "python"
    # The fresh venv sees the dependencies of the dev venv, but not its editable install:
    # a .pth path entry does not run the .pth hooks of that directory, so the ones the
    # dependencies need (cmeel's, for pin and proxsuite) are copied, the editable one is not.
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          check=True, capture_output=True, text=True).stdout.strip()
    dev_site = Path(sysconfig.get_paths()["purelib"])
    Path(site, "_deps.pth").write_text(str(dev_site) + "\n")
    for pth in dev_site.glob("*.pth"):
        if not pth.name.startswith("__editable__") and pth.name != "distutils-precedence.pth":
            Path(site, pth.name).write_text(pth.read_text())
    subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheel)], check=True)
    code = (
        "import umiable_bench, umiable_bench.tasks, umiable_bench.embodiments, umiable_bench.baselines, "
        "umiable_bench.leaderboard, umiable_bench.leaderboard.evaluate, umiable_bench.leaderboard.report, "
        "umiable_bench.tasks.demonstrator, umiable_bench.tasks.plans, umiable_bench.embodiments.oracle\n"
        "import gymnasium as gym\n"
        "from umiable_bench import registry\n"
        "assert '/venv/' in umiable_bench.__file__, umiable_bench.__file__\n"
        "ids = registry.env_ids()\n"
        "assert len(ids) == len(registry.TASKS) * len(registry.EMBODIMENTS) >= 4\n"
        "for i in ids:\n"
        "    env = gym.make(i); env.reset(seed=0); env.close()\n"
        "import importlib.resources as r\n"
        "assert r.files('umiable_bench.embodiments').joinpath('assets/umi_gripper.xml').is_file()\n"
        # the compiled kernels run from the installed copy, their cache where NUMBA_CACHE_DIR says
        "import torch\n"
        "from umiable_bench.baselines.fast_unet import CompiledUnet\n"
        "from umiable_bench.baselines.unet import ConditionalUnet1D\n"
        "net = ConditionalUnet1D(10, 44, down_dims=(16, 32)).eval()\n"
        "x, c = torch.randn(1, 16, 10), torch.randn(1, 44)\n"
        "with torch.no_grad():\n"
        "    assert (CompiledUnet(net)(x, 3, c) - net(x, 3, c)).abs().max() < 1e-4\n"
        # the UR10e's compiled servo loop, from the installed copy
        "import numpy as np\n"
        "env = gym.make('umiable/PegInHole-UR10e-v0'); env.reset(seed=0)\n"
        "a = np.zeros((16, 10)); a[:, 3] = a[:, 7] = 1.0; a[:, 9] = 0.04\n"
        "*_, info = env.step(a)\n"
        "assert 'failure' not in info and info['controller']['status'] == 'ok', info\n"
        "print(len(ids))\n"
    )
    cache = tmp_path / "numba-cache"
    out = subprocess.run([str(py), "-c", code], capture_output=True, text=True, cwd=tmp_path,
                         env={**os.environ, "NUMBA_CACHE_DIR": str(cache)})
    assert out.returncode == 0, out.stderr[-3000:]
    assert int(out.stdout.strip()) >= 4
    # an installed site-packages may be read-only: nothing was written beside the modules
    installed = Path(site) / "umiable_bench"
    assert not list(installed.rglob("*.nbi")), "numba cached into the installed package"
    assert list(cache.rglob("*unet_kernels*.nbi")), "numba's cache did not go to NUMBA_CACHE_DIR"
    assert list(cache.rglob("*servo_kernels.servo*.nbi")), "the servo loop was not cached"
    cli = subprocess.run([str(env_dir / "bin" / "umiable"), "list"], check=True, capture_output=True,
                         text=True, cwd=tmp_path)
    assert "umiable/PegInHole-Oracle-v0" in cli.stdout
