"""Forward-kinematics fixtures for ursa's simulated arms from an independent reference,
robotics-toolbox-python (PyPI `roboticstoolbox-python`, tested with 1.5.0):

- UR10 and IRB 140: the toolbox's standard DH models (`models.DH.UR10`, `models.DH.IRB140`),
  flange pose (position and rotation);
- KUKA LBR iiwa 14 R820: the toolbox's URDF model (`models.LBR`, frame `tool0`), flange
  position only (ursa's DH frames are oriented differently from the URDF's link frames).

Not part of the test run (the toolbox pulls matplotlib and friends); the JSON it writes is
committed and read by tests/reference_fixtures.rs. Run:

    python3 -m venv /tmp/rtb && /tmp/rtb/bin/pip install roboticstoolbox-python
    /tmp/rtb/bin/python scripts/make_robot_fixtures.py
"""

import json
import pathlib

import numpy as np
import roboticstoolbox as rtb

OUT = pathlib.Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "robot_fk.json"

# Joint ranges to draw from, degrees (within ursa's limits for every arm).
ARMS = {
    "ur10": (rtb.models.DH.UR10(), None, [(-180, 180)] * 6, True),
    "irb140": (
        rtb.models.DH.IRB140(),
        None,
        [(-180, 180), (-90, 100), (-220, 50), (-200, 200), (-115, 115), (-400, 400)],
        True,
    ),
    "iiwa14": (
        rtb.models.LBR(),
        "tool0",
        [(-170, 170), (-120, 120)] * 3 + [(-175, 175)],
        False,
    ),
}


def main():
    rng = np.random.default_rng(20261212)
    fixtures = {"generator": f"roboticstoolbox-python {rtb.__version__}", "arms": {}}
    for name, (robot, end, ranges, with_rotation) in ARMS.items():
        cases = []
        for i in range(25):
            q_deg = [0.0] * len(ranges) if i == 0 else [rng.uniform(lo, hi) for lo, hi in ranges]
            q = np.radians(q_deg)
            pose = robot.fkine(q, end=end) if end else robot.fkine(q)
            t = np.asarray(pose.A)
            case = {"q_deg": q_deg, "position_mm": (t[:3, 3] * 1000.0).tolist()}
            if with_rotation:
                case["rotation"] = t[:3, :3].tolist()
            cases.append(case)
        fixtures["arms"][name] = cases
    OUT.write_text(json.dumps(fixtures, indent=1) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
