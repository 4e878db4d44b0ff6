"""The four system configurations of the paper's Section V-A."""

from __future__ import annotations

from dataclasses import replace

from dbb_gym.sim.sheet import GraspLayout, SheetConfig

PAPER_SHEET = SheetConfig()  # 2 x 3 m, 7 x 11 = 77 nodes, 20 N/m, 0.5 N s/m, 0.025 kg

CONFIGURATION_NAMES = {
    1: "4 corner grippers, 20 N/m",
    2: "3 grippers, 20 N/m",
    3: "5 grippers, 20 N/m",
    4: "4 corner grippers, 200 N/m",
}


def paper_configuration(number: int) -> tuple[SheetConfig, GraspLayout]:
    """Sheet and grasp layout of configuration 1-4 of Section V-A.

    1. the 2 x 3 m sheet held at its four corners; 2. three grippers (two corners of one
    3 m side, the middle of the opposite side); 3. five grippers (four corners and the
    middle of one 3 m side); 4. as 1 with 200 N/m springs.
    """
    if number not in CONFIGURATION_NAMES:
        allowed = sorted(CONFIGURATION_NAMES)
        raise ValueError(f"configuration must be one of {allowed}, got {number!r}")
    sheet = replace(PAPER_SHEET, stiffness=200.0) if number == 4 else PAPER_SHEET
    layout = {1: GraspLayout.corners, 2: GraspLayout.paper_three, 3: GraspLayout.paper_five,
              4: GraspLayout.corners}[number](sheet)
    return sheet, layout
