"""The committed toy scenes in ``toy_data/``: two per synthetic layout family plus one barricaded crossing.

Regenerate (identical up to the floats' last bits, which differ between CPUs) with::

    python -m goirl_ref.scene.synthetic.toy_data            # writes ./toy_data next to the package
    python -m goirl_ref.scene.synthetic.toy_data --out DIR

Each scene is one ``.npz`` written by ``npz.save_scenario_npz`` and then re-zipped with fixed
member timestamps (``np.savez`` stamps members with the current time, so its bytes change from run to
run although the arrays do not). ``settings.json`` records the generator settings; ``README.md``
lists the files.

The barricade (the paper's Fig. 1 / 5) closes the exit arm of a junction that the focal could take
but does not: the focal's decision lane is found by following successors from the lane nearest to its
present position; among the arms it could turn into, the one farthest from its ground-truth future
gets a 3 m deep polygon across all its same-direction lanes, 0.5 m after the junction box
(``barricade.barricade_polygon``).
"""
from __future__ import annotations

import argparse
import json
import zipfile
from pathlib import Path

import numpy as np

from goirl_ref.scene.npz import save_scenario_npz
from goirl_ref.scene.barricade import barricade_polygon, block
from goirl_ref.scene.scenario import Scenario
from goirl_ref.scene.synthetic.layouts import LAYOUTS, make_scenarios
from goirl_ref.scene.synthetic.config import TrafficConfig
from goirl_ref.scene.synthetic.recording import RecordingConfig, settings_dict

SEED = 20250713
SCENES_PER_LAYOUT = 2
ZIP_DATE = (1980, 1, 1, 0, 0, 0)
DEFAULT_OUT = Path(__file__).resolve().parents[3] / "toy_data"


def save_npz_reproducible(scenario: Scenario, path) -> Path:
    """``save_scenario_npz`` with fixed zip member dates (same scenario -> same bytes)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    save_scenario_npz(scenario, tmp)
    with zipfile.ZipFile(tmp) as src, zipfile.ZipFile(path, "w") as dst:
        for member in src.infolist():
            info = zipfile.ZipInfo(member.filename, date_time=ZIP_DATE)
            info.compress_type, info.external_attr = zipfile.ZIP_DEFLATED, 0o644 << 16
            dst.writestr(info, src.read(member.filename))
    tmp.unlink()
    return path


def toy_scenes() -> list:
    """``(name, Scenario)`` pairs: ``<layout>_<k>`` for every family, then ``crossing_barricade``."""
    rng = np.random.default_rng(SEED)
    out = []
    for layout in LAYOUTS:
        scenes = make_scenarios(rng, SCENES_PER_LAYOUT, layout, scenes_per_run=1, runs_per_batch=1)
        out += [(f"{layout}_{k}", s) for k, s in enumerate(scenes)]
    candidates = make_scenarios(rng, 8, "crossing", scenes_per_run=1, runs_per_batch=1, with_info=True)
    scenario = next(s for s, info in candidates if info.junction and info.maneuver in ("left", "right", "straight"))
    out.append(("crossing_barricade", block(scenario, barricade_polygon(scenario))))
    return out


README = """# toy_data

Small synthetic scenes committed with goirl-ref (generated, do not edit by hand):

{files}

Regenerate (identical up to the floats' last bits, which differ between CPUs) from the repository root with

    python -m goirl_ref.scene.synthetic.toy_data

Each file is one `Scenario` (`goirl_ref.scene.npz.load_scenario_npz`): 10 Hz, 20 observed + 30 future steps,
agents, the lane graph and drivable areas of a `goirl_ref.scene.synthetic.layouts` layout, traffic from
`goirl_ref.scene.synthetic.traffic`. `crossing_barricade.npz` has one blocked region (the paper's
barricade) across an exit arm the focal could take but does not. Generator settings: `settings.json`.
"""


def write_toy_data(out_dir=DEFAULT_OUT) -> list:
    """Write the toy scenes, ``settings.json`` and ``README.md`` into ``out_dir``; returns the paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, scenario in toy_scenes():
        paths.append(save_npz_reproducible(scenario, out_dir / f"{name}.npz"))
    settings = dict(seed=SEED, scenes_per_layout=SCENES_PER_LAYOUT, layouts=list(LAYOUTS), n_observed=20, n_future=30,
                    traffic=json.loads(json.dumps(settings_dict(TrafficConfig(), RecordingConfig()))))
    (out_dir / "settings.json").write_text(json.dumps(settings, indent=2) + "\n")
    files = "\n".join(f"- `{p.name}` ({p.stat().st_size // 1024} KiB)" for p in paths)
    (out_dir / "README.md").write_text(README.format(files=files))
    return paths + [out_dir / "settings.json", out_dir / "README.md"]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m goirl_ref.scene.synthetic.toy_data", description=__doc__.split("\n")[0])
    parser.add_argument("--out", default=str(DEFAULT_OUT), help="output folder (default: toy_data/ of the checkout)")
    args = parser.parse_args(argv)
    paths = write_toy_data(args.out)
    total = sum(p.stat().st_size for p in paths)
    print(f"wrote {len(paths)} files, {total / 1024:.0f} KiB, to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
