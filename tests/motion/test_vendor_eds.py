"""Real vendors' CiA 402 data sheets (``sim/drive/eds/``, provenance in its README, and the
Nanotec file of ``data/canopen``): simulated drives and the motion node both given
the file, a full scan with an over-current and a resume; a drive whose file lacks what the
beam needs is refused at start with the object named."""

from pathlib import Path

import pytest

from nodes.lib import datasets
from tests.motion import scenarios as sc
from tests.motion.mo_helpers import Procs, wait_for

EDS_DIR = Path(__file__).resolve().parents[2] / "sim" / "drive" / "eds"
# what each refused file lacks (from the files themselves, see the README's table)
REFUSED = {
    "faulhaber_mcdc_cf.eds": "0x1017",
    "schunk_prl120.eds": "0x6098",
    "yiyou_euservo.eds": "0x6098",
}
FILES = sorted(p.name for p in EDS_DIR.glob("*.eds"))
USABLE = [f for f in FILES if f not in REFUSED]
STATIONS = [0.15, 0.45, 0.3, 0.6, 0.15, 0.45]  # the fault comes on one of the moves


def test_the_vendor_files_are_there():
    assert len(USABLE) >= 3 and set(REFUSED) <= set(FILES)
    assert (EDS_DIR / "README.md").read_text().count("| `") >= len(FILES)


@pytest.mark.parametrize(
    "eds", USABLE + [str(datasets.VENDOR_EDS)], ids=USABLE + ["nanotec_C5-E-2-09.eds"]
)
def test_full_scan_with_a_fault_and_a_resume(tmp_path, eds):
    path = eds if "/" in eds else str(EDS_DIR / eds)
    rig = sc.Rig(tmp_path, eds=path, stations=STATIONS)
    try:
        rig.start()
        rig.begin()
        out = sc.run_scenario(rig, "over-current EMCY")
        assert not out.error, out.error + "\n" + rig.procs.log("motion")[-3000:]
        assert wait_for(lambda: rig.col.get("motion/events", "scan_event", event="done"), 60), (
            rig.procs.log("motion")[-3000:]
        )
        rig.check_halts()
        assert rig.halted() == list(range(len(STATIONS)))
    finally:
        rig.close()


@pytest.mark.parametrize("eds,lacks", sorted(REFUSED.items()))
def test_a_drive_lacking_a_mandatory_object_is_refused_naming_it(tmp_path, eds, lacks):
    procs = Procs(tmp_path)
    try:
        procs.hub()
        p = procs.node(
            "motion",
            "nodes.motion",
            "-p",
            f"channel={procs.channel}",
            "-p",
            f"eds={EDS_DIR / eds}",
            "-p",
            "travel=[0.0, 1.0]",
        )
        assert p.wait(60) == 1
        log = procs.log("motion")
        assert "drives not usable" in log and lacks in log, log
    finally:
        procs.close()
