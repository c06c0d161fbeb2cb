"""The built wheel installs into a fresh venv and registers every id from there."""
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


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
        "print(len(ids))\n"
    )
    out = subprocess.run([str(py), "-c", code], capture_output=True, text=True, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    assert int(out.stdout.strip()) >= 4
    cli = subprocess.run([str(env_dir / "bin" / "umiable"), "list"], check=True, capture_output=True,
                         text=True, cwd=tmp_path)
    assert "umiable/PegInHole-Oracle-v0" in cli.stdout
