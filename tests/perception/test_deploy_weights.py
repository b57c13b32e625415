"""Deploying own weights: drone.toml's [perception] and `sim --detector/--dan/--threshold`
name the detector, the DAN and the threshold; bad or mismatched weights (missing, not a
detector, a DAN of another backbone, a threshold outside (0, 1)) are one clear error before
takeoff: `run` start-up and `mission-file check --config` exit 2 with one line."""

import json
import shutil
from pathlib import Path

import pytest
import torch

from companion.config import PerceptionSection, ServiceConfig, parse_config
from companion.errors import ConfigError
from companion.perception import Pipeline, perception_needed, pipeline_for
from models.detector import WEIGHTS_DIR, backbone_fingerprint, load_detector, load_meta
from models.errors import ModelError
from swarm_companion import cli

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[2]
MISSION = ROOT / "examples" / "missions" / "amatrice.toml"  # drones uav1..uav5


def copy_weights(name: str, dst: Path, **meta_changes) -> Path:
    """A copy of shipped weights ``name`` ("detector" / "dan") at ``dst`` (.pt + .json)."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy(WEIGHTS_DIR / f"{name}.pt", dst)
    meta = {**load_meta(WEIGHTS_DIR / f"{name}.pt"), **meta_changes}
    meta = {k: v for k, v in meta.items() if v is not None}
    dst.with_suffix(".json").write_text(json.dumps(meta))
    return dst


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    """Good and bad weights files: a copy of the shipped detector with its own threshold,
    a detector of another backbone (one backbone weight changed), a DAN that names its
    detector file instead of a fingerprint, files that are not detector weights."""
    root = tmp_path_factory.mktemp("weights")
    mine = copy_weights("detector", root / "mine" / "detector.pt", threshold=0.5)
    other = copy_weights("detector", root / "other" / "detector.pt")
    state = torch.load(other, weights_only=True)
    state["backbone.stage1.0.0.weight"] = state["backbone.stage1.0.0.weight"] * 1.01
    torch.save(state, other)
    named = copy_weights(
        "dan", root / "other" / "dan.pt", detector_backbone=None, detector=str(other)
    )
    lost = copy_weights(
        "dan", root / "lost" / "dan.pt", detector_backbone=None, detector="/gone.pt"
    )
    garbage = root / "garbage.pt"
    garbage.write_bytes(b"not a torch file")
    garbage.with_suffix(".json").write_text(json.dumps(load_meta(WEIGHTS_DIR / "detector.pt")))
    bare = root / "bare" / "detector.pt"
    bare.parent.mkdir()
    shutil.copy(WEIGHTS_DIR / "detector.pt", bare)  # no .json beside it
    bad_threshold = copy_weights("detector", root / "bt" / "detector.pt", threshold=1.7)
    return {
        "mine": mine,
        "other": other,
        "named": named,
        "lost": lost,
        "garbage": garbage,
        "bare": bare,
        "bad_threshold": bad_threshold,
        "shipped_dan": WEIGHTS_DIR / "dan.pt",
        "root": root,
    }


def test_shipped_pair_loads_and_its_dan_records_the_backbone():
    p = Pipeline(threads=1)
    assert p.threshold == load_meta(WEIGHTS_DIR / "detector.pt")["threshold"]
    assert p.dan_meta["detector_backbone"] == backbone_fingerprint(p.detector)


def test_own_detector_threshold_is_the_one_stored_with_it_unless_overridden(weights):
    assert Pipeline(weights["mine"], threads=1).threshold == 0.5  # same backbone as shipped DAN
    assert Pipeline(weights["mine"], threshold=0.42, threads=1).threshold == 0.42
    # a DAN whose metadata names its detector file (no fingerprint) works with that detector
    assert Pipeline(weights["other"], weights["named"], threads=1).dan_meta["detector"]


@pytest.mark.parametrize(
    "detector,dan,threshold,message",
    [
        ("{root}/none.pt", None, None, "detector weights not found: "),
        ("{shipped_dan}", None, None, "not a detector checkpoint"),
        ("{garbage}", None, None, "not detector weights: cannot read it"),
        ("{bare}", None, None, "no metadata detector.json beside it"),
        ("{bad_threshold}", None, None, "stored threshold must be a number in (0, 1), got 1.7"),
        (None, "{root}/none.pt", None, "DAN weights not found: "),
        (None, "{mine}", None, "not a DAN checkpoint"),
        ("{other}", None, None, "DAN trained on another detector backbone"),
        (None, "{named}", None, "DAN trained on another detector backbone"),
        (None, "{lost}", None, "cannot tell which detector this DAN was trained on"),
        (None, None, 1.5, "threshold must be a number in (0, 1), got 1.5"),
        (None, None, 0.0, "threshold must be a number in (0, 1), got 0.0"),
    ],
)
def test_bad_or_mismatched_weights_are_one_model_error(weights, detector, dan, threshold, message):
    fmt = {k: str(v) for k, v in weights.items()}
    detector = detector and detector.format(**fmt)
    dan = dan and dan.format(**fmt)
    with pytest.raises(ModelError) as err:
        Pipeline(detector, dan, threshold=threshold, threads=1)
    text = str(err.value)
    assert message in text and "\n" not in text
    # the same, from a drone's config: a ConfigError naming [perception]
    if (
        threshold is None
        and Path(detector or WEIGHTS_DIR).exists()
        and Path(dan or WEIGHTS_DIR).exists()
    ):
        cfg = ServiceConfig(perception=PerceptionSection(detector=detector, dan=dan))
        with pytest.raises(ConfigError, match="^perception: ") as err2:
            pipeline_for(cfg)
        assert message in str(err2.value)


def test_perception_section_parsed_relative_to_the_config(weights, tmp_path):
    mine = weights["mine"]
    cfg = parse_config(
        f'[perception]\ndetector = "{mine.name}"\nthreshold = 0.45\nmax_detections = 200\n',
        "drone.toml",
        str(mine.parent),
    )
    assert Path(cfg.perception.detector) == mine and cfg.perception.dan is None
    p = pipeline_for(cfg)
    assert (p.threshold, p.max_detections) == (0.45, 200)
    for text, problem in [
        ("threshold = 1.0", "perception.threshold: must be < 1, got 1"),
        ("threshold = -0.2", "perception.threshold: must be > 0"),
        ('detector = "missing.pt"', "perception.detector: missing.pt: cannot read"),
        ("max_detections = 0", "perception.max_detections: must be >= 1"),
    ]:
        with pytest.raises(ConfigError, match=problem):
            parse_config(f"[perception]\n{text}\n", "drone.toml", str(tmp_path))


def test_weights_are_loaded_at_start_up_only_when_the_drone_has_a_camera_or_names_them():
    from geo.mission import load_mission

    m = load_mission(MISSION)
    plain = parse_config('[drone]\nid = "uav1"\n')
    assert not perception_needed(plain) and not perception_needed(plain, m)
    assert perception_needed(parse_config('[camera]\nsource = "0"\n'))
    assert perception_needed(parse_config("[perception]\nthreshold = 0.4\n"))


def run_cli(argv, capsys):
    code = cli.main(argv)
    return code, capsys.readouterr().err.strip()


def test_mission_file_check_with_config_refuses_bad_weights(weights, tmp_path, capsys):
    cfg = tmp_path / "drone.toml"
    cfg.write_text(f'[drone]\nid = "uav1"\n[perception]\ndetector = "{weights["other"]}"\n')
    code, err = run_cli(["mission-file", "check", str(MISSION), "--config", str(cfg)], capsys)
    assert code == 2 and len(err.splitlines()) == 1, err
    assert "perception: " in err and "DAN trained on another detector backbone" in err
    cfg.write_text(f'[drone]\nid = "uav1"\n[perception]\ndetector = "{weights["mine"]}"\n')
    code, err = run_cli(["mission-file", "check", str(MISSION), "--config", str(cfg)], capsys)
    assert code == 0, err


@pytest.mark.timeout(300)
def test_run_refuses_bad_weights_at_start_up_exit_2_one_line(weights, tmp_path, capsys):
    """Before connecting to the autopilot (there is none: past the check, `run` would wait
    for it until the timeout)."""
    cfg = tmp_path / "drone.toml"
    cfg.write_text(
        '[autopilot]\nurl = "udpout:127.0.0.1:9"\n'
        f'[perception]\ndetector = "{weights["shipped_dan"]}"\n'
    )
    code, err = run_cli(["run", "--config", str(cfg)], capsys)
    lines = err.splitlines()
    assert code == 2 and len(lines) == 1, err
    assert (
        lines[0].startswith("swarm-companion: error: perception: ") and "not a detector" in lines[0]
    )


@pytest.mark.parametrize(
    "argv,message",
    [
        (["--threshold", "1.2"], "--threshold: must be < 1"),
        (["--threshold", "nan"], "--threshold: must be finite"),
        (["--detector", "{root}/none.pt"], "detector weights not found"),
        (["--detector", "{other}"], "DAN trained on another detector backbone"),
        (["--dan", "{mine}"], "not a DAN checkpoint"),
    ],
)
def test_sim_refuses_bad_weights_before_starting(weights, argv, message, capsys, tmp_path):
    argv = [a.format(**{k: str(v) for k, v in weights.items()}) for a in argv]
    code, err = run_cli(["sim", "--out", str(tmp_path / "run"), *argv], capsys)
    assert code == 2 and len(err.splitlines()) == 1 and message in err, err


def test_sim_passes_the_weights_into_the_drones_configs(weights, tmp_path):
    from sitl_harness.sim import SimOptions, Simulation

    sim = Simulation(
        SimOptions(
            out=str(tmp_path / "run"),
            plot=False,
            drones=2,
            detector=str(weights["mine"]),
            threshold=0.4,
        )
    )
    sim.build()
    sim.out.mkdir(parents=True)
    path = sim.write_configs(["udpout:127.0.0.1:14550"] * 2, "127.0.0.1", 1883)[1]
    cfg = parse_config(path.read_text(), label=path.name, base_dir=str(path.parent))
    assert cfg.perception == PerceptionSection(detector=str(weights["mine"]), threshold=0.4)
    p = pipeline_for(cfg)
    assert p.threshold == 0.4
    assert load_detector(cfg.perception.detector)[1]["threshold"] == 0.5


@pytest.mark.timeout(600)
def test_train_dan_records_the_backbone_it_was_trained_on(tmp_path, capsys):
    """A DAN trained by `train dan` names its detector backbone, so the deployment check
    matches it without the detector file its metadata names."""
    import json

    from companion.perception import Pipeline
    from models.detector import WEIGHTS_DIR, backbone_fingerprint, load_detector

    out = tmp_path / "dan.pt"
    argv = ["train", "dan", "--seeds", "0", "--frames", "6", "--steps", "2", "--pairs", "2"]
    argv += ["--eval-seeds", "1000", "--eval-frames", "3", "--threads", "1", "--out", str(out)]
    code, err = run_cli(argv, capsys)
    assert code == 0, err
    meta = json.loads(out.with_suffix(".json").read_text())
    shipped = backbone_fingerprint(load_detector(WEIGHTS_DIR / "detector.pt")[0])
    assert meta["detector_backbone"] == shipped
    meta["detector"] = str(tmp_path / "gone.pt")  # only the fingerprint is left to match on
    out.with_suffix(".json").write_text(json.dumps(meta))
    assert Pipeline(dan_path=out).dan_meta["detector_backbone"] == shipped
