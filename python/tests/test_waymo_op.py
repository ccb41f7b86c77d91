"""scenemotion.waymo against the outputs of Waymo's own op (fixtures made by
make_waymo_op_fixtures.py with waymo-open-dataset-tf-2-12-0 1.6.7 and TensorFlow 2.13, and the
`before_2024_` ones with waymo-open-dataset-tf-2-11-0 1.6.1 and TensorFlow 2.11: the
classification before March 2024)."""
import numpy as np
import pytest

from conftest import FIXTURES
from scenemotion import waymo

ARGUMENTS = [
    "prediction_trajectory",
    "prediction_score",
    "ground_truth_trajectory",
    "ground_truth_is_valid",
    "prediction_ground_truth_indices",
    "prediction_ground_truth_indices_mask",
    "object_type",
]
OUTPUTS = ["min_ade", "min_fde", "miss_rate", "overlap_rate", "mean_average_precision"]
CASES = sorted(p.stem for p in FIXTURES.glob("*.npz"))


def load(case):
    data = np.load(FIXTURES / f"{case}.npz")
    return {k: data[k] for k in ARGUMENTS}, data


def test_every_case_of_the_fixtures_is_there():
    # Ten cases with the challenge's config and three with another, for each classification.
    assert len(CASES) == 26, CASES
    assert sum(c.startswith("before_2024_") for c in CASES) == 13
    assert sum("other_config" in c for c in CASES) == 6


@pytest.mark.parametrize("case", CASES)
def test_the_values_of_the_op(case):
    inputs, data = load(case)
    config = data["config"].tobytes()
    result = waymo.motion_metrics(**inputs, config=config, classification=str(data["classification"]))
    for i, name in enumerate(OUTPUTS):
        np.testing.assert_allclose(result[i], data[name], rtol=0, atol=1e-6, err_msg=f"{case}: {name}")
    assert result.soft_mean_average_precision.shape == data["mean_average_precision"].shape
    assert [str(n) for n in data["names"]] == waymo.metric_names(config)


def test_the_classifications_differ_on_the_fixtures_as_the_two_releases_do():
    """Where the two releases of the op give another mAP on the same batch, so do ours."""
    differ = 0
    for case in (c for c in CASES if not c.startswith("before_2024_")):
        now, before = load(case)[1], load("before_2024_" + case)[1]
        if not np.allclose(now["mean_average_precision"], before["mean_average_precision"], atol=1e-6):
            differ += 1
            inputs = load(case)[0]
            config = now["config"].tobytes()
            ours_now = waymo.motion_metrics(**inputs, config=config).mean_average_precision
            ours_before = waymo.motion_metrics(**inputs, config=config, classification="before-2024").mean_average_precision
            assert not np.allclose(ours_now, ours_before, atol=1e-6), case
        for name in OUTPUTS[:4]:
            np.testing.assert_array_equal(now[name], before[name], err_msg=f"{case}: only mAP depends on it")
    assert differ >= 3, "the fixtures exercise the change"


def test_the_config_as_bytes_text_or_none_gives_the_same_values():
    inputs, data = load("marginal")
    by_bytes = waymo.motion_metrics(**inputs, config=(FIXTURES / "challenge_config.bin").read_bytes())
    by_text = waymo.motion_metrics(**inputs, config=(FIXTURES / "challenge_config.txt").read_text())
    default = waymo.motion_metrics(**inputs)
    for a, b, c in zip(by_bytes, by_text, default):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)


def test_the_breakdown_names_in_the_ops_order():
    names = waymo.metric_names()
    assert names[:4] == ["TYPE_VEHICLE_5", "TYPE_VEHICLE_9", "TYPE_VEHICLE_15", "TYPE_PEDESTRIAN_5"]
    assert len(names) == 9


@pytest.mark.parametrize(
    "text, message",
    [
        ("track_steps_per_second: 5", "track_steps_per_second = 5 is not supported"),
        ("track_future_samples: 40", "track_future_samples = 40 is not supported"),
        ("max_predictions: 0", "max_predictions = 0 must be at least 1"),
        ("speed_lower_bound: 12.0", "speed_lower_bound = 12.0 must be below speed_upper_bound = 11.0"),
        ("step_configurations { measurement_step: 16 lateral_miss_threshold: 1 longitudinal_miss_threshold: 2 }",
         r"step_configurations\[3\].measurement_step = 16 is outside the 16 predicted points"),
        ("step_configurations { measurement_step: 5 lateral_miss_threshold: 1 longitudinal_miss_threshold: 2 }",
         r"step_configurations\[3\].measurement_step = 5 appears twice"),
        ("step_configurations { measurement_step: 3 lateral_miss_threshold: -1 longitudinal_miss_threshold: 2 }",
         r"step_configurations\[3\].lateral_miss_threshold = -1.0 must be finite and not negative"),
    ],
)
def test_a_config_the_metrics_cannot_honour_is_refused_by_name(text, message):
    config = (FIXTURES / "challenge_config.txt").read_text()
    field = text.split(":")[0].split(" ")[0]
    lines = [l for l in config.splitlines() if field == "step_configurations" or not l.startswith(field)]
    with pytest.raises(ValueError, match=message):
        waymo.metric_names("\n".join(lines + [text]))


def test_a_config_without_step_configurations_is_refused():
    config = (FIXTURES / "challenge_config.txt").read_text()
    without = [l for l in config.splitlines() if "measurement_step" not in l]
    with pytest.raises(ValueError, match="step_configurations is empty"):
        waymo.MotionMetrics("\n".join(without))


def test_another_config_names_its_own_breakdowns_and_an_unknown_classification_is_refused():
    _, data = load("other_config_marginal")
    names = waymo.metric_names(data["config"].tobytes())
    assert names[:4] == ["TYPE_VEHICLE_3", "TYPE_VEHICLE_11", "TYPE_VEHICLE_7", "TYPE_VEHICLE_15"]
    assert len(names) == 12
    with pytest.raises(ValueError, match="classification: '2023'"):
        waymo.MotionMetrics(classification="2023")
    with pytest.raises(ValueError, match="another config"):
        waymo.MotionMetrics().merge(waymo.MotionMetrics(classification="before-2024"))


def test_a_damaged_serialized_config_is_named():
    with pytest.raises(ValueError, match="config"):
        waymo.metric_names(b"\x08")


def test_the_accumulator_does_not_depend_on_how_the_split_is_cut():
    inputs, _ = load("marginal")
    whole = waymo.MotionMetrics()
    whole.update(**inputs)
    pieces = waymo.MotionMetrics()
    for b in range(inputs["prediction_trajectory"].shape[0]):
        pieces.update(**{k: v[b:b + 1] for k, v in inputs.items()})
    ranks = [waymo.MotionMetrics(), waymo.MotionMetrics()]
    for b in range(inputs["prediction_trajectory"].shape[0]):
        ranks[b % 2].update(**{k: v[b:b + 1] for k, v in inputs.items()})
    merged = ranks[0].merge(ranks[1])
    a, b, c = whole.compute(), pieces.compute(), merged.compute()
    assert a.keys() == b.keys() == c.keys()
    for key in a:
        assert a[key] == pytest.approx(b[key], abs=1e-6), key
        assert a[key] == pytest.approx(c[key], abs=1e-6), key
    assert whole.predictions == pieces.predictions == merged.predictions == 32
    assert "TYPE_VEHICLE_5/min_ade" in a and "mean_average_precision" in a
    assert "soft_mean_average_precision" in a
    whole.reset()
    assert whole.predictions == 0
    assert whole.compute()["min_ade"] == -1.0


def test_one_update_equals_one_op_call():
    inputs, data = load("padded")
    metrics = waymo.MotionMetrics()
    metrics.update(**inputs)
    np.testing.assert_allclose(metrics.compute_arrays().min_ade, data["min_ade"], atol=1e-6)


def test_other_dtypes_are_converted_where_nothing_is_lost_and_refused_otherwise():
    inputs, data = load("joint")
    converted = dict(inputs)
    converted["prediction_trajectory"] = inputs["prediction_trajectory"].astype(np.float64)
    converted["prediction_ground_truth_indices"] = inputs["prediction_ground_truth_indices"].astype(np.int32)
    converted["object_type"] = inputs["object_type"].tolist()
    result = waymo.motion_metrics(**converted)
    np.testing.assert_allclose(result.min_ade, data["min_ade"], atol=1e-6)
    refused = dict(inputs)
    refused["prediction_ground_truth_indices"] = inputs["prediction_ground_truth_indices"].astype(np.float32)
    with pytest.raises(ValueError, match="prediction_ground_truth_indices: dtype float32"):
        waymo.motion_metrics(**refused)


def bad(case="marginal", **changes):
    inputs, _ = load(case)
    inputs.update(changes)
    return inputs


@pytest.mark.parametrize(
    "changes, message",
    [
        # Waymo's op aborts the interpreter on this one (Check failed: pred_score.dim_size(2) == top_k).
        (lambda i: {"prediction_score": i["prediction_score"][..., :3]}, r"prediction_score: shape \(4, 8, 3\) where \[B, M, K\]"),
        (lambda i: {"prediction_trajectory": i["prediction_trajectory"][0]}, "prediction_trajectory: shape .* of rank 5"),
        (lambda i: {"prediction_trajectory": np.repeat(i["prediction_trajectory"], 5, axis=4)}, "16 points at 2 Hz"),
        (lambda i: {"ground_truth_trajectory": i["ground_truth_trajectory"][:, :, :80]}, "ground_truth_trajectory: shape"),
        (lambda i: {"ground_truth_is_valid": i["ground_truth_is_valid"][:, :5]}, "ground_truth_is_valid: shape"),
        (lambda i: {"object_type": i["object_type"][:, :5]}, "object_type: shape"),
        (lambda i: {"prediction_ground_truth_indices_mask": i["prediction_ground_truth_indices_mask"][:, :2]}, "prediction_ground_truth_indices_mask: shape"),
        (lambda i: {"prediction_ground_truth_indices": i["prediction_ground_truth_indices"] + 100}, "outside the 16 objects"),
        (lambda i: {"prediction_ground_truth_indices": i["prediction_ground_truth_indices"] - 100}, "outside the 16 objects"),
        (lambda i: {"prediction_trajectory": np.where(np.arange(16)[:, None] == 3, np.nan, i["prediction_trajectory"])}, "prediction_trajectory: a value that is not finite"),
        (lambda i: {"prediction_score": np.full_like(i["prediction_score"], np.inf)}, "prediction_score: a value that is not finite"),
        (lambda i: {"ground_truth_trajectory": np.full_like(i["ground_truth_trajectory"], np.nan)}, "ground_truth_trajectory: a value that is not finite"),
        (lambda i: {"object_type": i["object_type"].astype(str)}, "object_type: dtype"),
        (lambda i: {"ground_truth_is_valid": None}, "ground_truth_is_valid: None"),
    ],
)
def test_bad_input_is_a_value_error_naming_the_argument(changes, message):
    inputs, _ = load("marginal")
    inputs.update(changes(inputs))
    metrics = waymo.MotionMetrics()
    with pytest.raises(ValueError, match=message):
        metrics.update(**inputs)
    assert metrics.predictions == 0, "a refused batch adds nothing"


def test_nan_where_the_ground_truth_is_invalid_is_allowed():
    inputs, data = load("invalid_steps")
    gt = inputs["ground_truth_trajectory"].copy()
    gt[~inputs["ground_truth_is_valid"]] = np.nan
    inputs["ground_truth_trajectory"] = gt
    waymo.motion_metrics(**inputs)


def test_objects_with_the_array_protocol_are_taken_as_arrays():
    """What a CPU torch tensor offers (`__array__`), without torch."""

    class Tensor:
        def __init__(self, array):
            self.array = array

        def __array__(self, dtype=None, copy=None):
            return self.array if dtype is None else self.array.astype(dtype)

    inputs, data = load("joint")
    result = waymo.motion_metrics(**{k: Tensor(v) for k, v in inputs.items()})
    np.testing.assert_allclose(result.min_ade, data["min_ade"], atol=1e-6)
