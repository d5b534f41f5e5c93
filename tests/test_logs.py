"""Flight logs: file formats, the checks that reject broken files, attitude conversions."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from torch_gtddp.models.quadrotor import rotation_matrix
from torch_gtddp.quaternions import euler_zxy_from_quaternion, quaternion_from_euler_zxy
from torch_gtddp.training.logs import (
    FlightLog,
    load_log,
    load_logs,
    save_log,
    unwrap_angles,
)


def flight_arrays(count: int = 50, dt: float = 0.01, wind: bool = True, seed: int = 0) -> dict[str, np.ndarray]:
    """A plausible flight: random but sane values, a yaw that turns through several 2 pi."""
    rng = np.random.default_rng(seed)
    t = 0.3 + dt * np.arange(count)
    euler = np.column_stack(
        (0.3 * np.sin(t), 0.2 * np.cos(2 * t), 40.0 * t)  # psi crosses +-pi several times
    )
    quat = Rotation.from_euler("ZXY", euler[:, [2, 0, 1]]).as_quat()  # scalar last
    quat[::3] *= -1.0  # sign flips across time are legal
    arrays = {
        "t": t,
        "pos": rng.normal(size=(count, 3)),
        "vel": rng.normal(size=(count, 3)),
        "quat": quat,
        "body_rates": rng.normal(size=(count, 3)),
        "rotor_speeds": rng.uniform(300, 900, size=(count, 4)),
        "rotor_speeds_cmd": rng.uniform(300, 900, size=(count, 4)),
    }
    if wind:
        arrays["wind"] = rng.normal(size=(count, 3))
    return arrays


def write_npz(path, arrays):
    np.savez(path, **arrays)
    return path


def test_npz_and_csv_of_the_same_flight_load_to_identical_tensors(tmp_path):
    source = load_log(write_npz(tmp_path / "a.npz", flight_arrays()))
    csv_path = save_log(source, tmp_path / "a.csv")
    npz_path = save_log(source, tmp_path / "b.npz")
    from_csv, from_npz = load_log(csv_path), load_log(npz_path)
    for key in ("t", "pos", "vel", "quat", "body_rates", "rotor_speeds", "rotor_speeds_cmd", "wind"):
        original = torch.from_numpy(flight_arrays()[key])
        assert torch.equal(getattr(from_csv, key), original), key
        assert torch.equal(getattr(from_npz, key), original), key
        assert getattr(from_csv, key).dtype == torch.float64
    assert from_csv.source == str(csv_path)


def test_a_log_without_wind_round_trips_with_wind_none(tmp_path):
    log = load_log(write_npz(tmp_path / "a.npz", flight_arrays(wind=False)))
    assert log.wind is None
    assert load_log(save_log(log, tmp_path / "a.csv")).wind is None


def test_dt_and_states(tmp_path):
    arrays = flight_arrays()
    log = load_log(write_npz(tmp_path / "a.npz", arrays))
    assert log.dt == pytest.approx(0.01, rel=1e-12)
    states = log.states()
    assert states.shape == (50, 16)
    assert torch.equal(states[:, 0:3], log.pos) and torch.equal(states[:, 12:16], log.rotor_speeds)
    # Unwrapped yaw: the 40 rad/s ramp itself, not a saw tooth.
    expected_yaw = torch.from_numpy(40.0 * arrays["t"])
    assert torch.allclose(states[:, 5] - states[0, 5], expected_yaw - expected_yaw[0], atol=1e-9)
    assert torch.allclose(states[:, 3], torch.from_numpy(0.3 * np.sin(arrays["t"])), atol=1e-12)


def test_euler_conversion_matches_scipy_and_our_rotation_matrix():
    generator = np.random.default_rng(1)
    quat = Rotation.random(200, random_state=generator).as_quat()
    euler = euler_zxy_from_quaternion(torch.from_numpy(quat))
    # scipy's intrinsic "ZXY" returns (psi, phi, theta).
    psi_phi_theta = Rotation.from_quat(quat).as_euler("ZXY")
    expected = torch.from_numpy(psi_phi_theta[:, [1, 2, 0]])
    assert torch.allclose(euler, expected, atol=1e-10)
    assert torch.allclose(rotation_matrix(euler), torch.from_numpy(Rotation.from_quat(quat).as_matrix()), atol=1e-12)
    # The inverse gives the same rotation (q or -q).
    back = quaternion_from_euler_zxy(euler).numpy()
    assert np.allclose(np.abs((back * quat).sum(-1)), 1.0, atol=1e-12)
    # Either sign of the quaternion gives the same angles.
    assert torch.allclose(euler_zxy_from_quaternion(-torch.from_numpy(quat)), euler, atol=1e-12)


def test_unwrap_across_two_pi():
    truth = torch.linspace(-1.0, 20.0, 300, dtype=torch.float64)
    wrapped = torch.atan2(torch.sin(truth), torch.cos(truth))
    assert (wrapped.diff().abs() > 6).any()  # the test data does jump
    assert torch.allclose(unwrap_angles(wrapped), truth, atol=1e-12)
    assert torch.allclose(unwrap_angles(wrapped.reshape(1, -1).repeat(2, 1), dim=1)[1], truth, atol=1e-12)
    assert np.allclose(unwrap_angles(wrapped).numpy(), np.unwrap(wrapped.numpy()))


@pytest.mark.parametrize(
    "break_it, message",
    [
        (lambda a: a.pop("quat"), "missing key(s) ['quat']"),
        (lambda a: a.__setitem__("pos", a["pos"][:, :2]), "'pos' must have shape (50, 3)"),
        (lambda a: a["vel"].__setitem__((17, 1), np.nan), "row 17: 'vel' is not finite"),
        (lambda a: a["wind"].__setitem__((5, 0), np.inf), "row 5: 'wind' is not finite"),
        (lambda a: a["t"].__setitem__(23, a["t"][22]), "row 23: time does not increase"),
        (lambda a: a["t"].__setitem__(23, a["t"][21]), "row 23: time does not increase"),
        (lambda a: a["t"].__setitem__(slice(30, None), a["t"][30:] + 0.002), "row 30: irregular sampling"),
        (lambda a: a["quat"].__setitem__(12, 1.01 * a["quat"][12]), "row 12: quaternion"),
        (lambda a: a["pos"].__setitem__((8, 2), 2e3), "row 8: |pos|"),
        (lambda a: a["vel"].__setitem__((9, 0), 150.0), "row 9: |vel|"),
        (lambda a: a["body_rates"].__setitem__((10, 0), 150.0), "row 10: |body_rates|"),
        (lambda a: a["rotor_speeds"].__setitem__((11, 3), -1.0), "row 11: 'rotor_speeds'"),
        (lambda a: a["rotor_speeds_cmd"].__setitem__((13, 0), 2e4), "row 13: 'rotor_speeds_cmd'"),
        (lambda a: a["wind"].__setitem__((14, 0), 60.0), "row 14: |wind|"),
    ],
)
@pytest.mark.parametrize("suffix", [".npz", ".csv"])
def test_each_kind_of_bad_log_is_rejected_naming_file_and_row(tmp_path, break_it, message, suffix):
    arrays = flight_arrays()
    break_it(arrays)
    path = tmp_path / f"broken{suffix}"
    if suffix == ".npz":
        write_npz(path, arrays)
    else:
        write_csv_by_hand(path, arrays)
    with pytest.raises(ValueError) as error:
        load_log(path)
    text = str(error.value)
    assert str(path) in text
    if suffix == ".csv":  # a CSV has columns, not keys and shapes
        message = {
            "missing key(s) ['quat']": "missing column(s) ['quat_0', 'quat_1', 'quat_2', 'quat_3']",
            "'pos' must have shape (50, 3)": "missing column(s) ['pos_2']",
        }.get(message, message)
    assert message in text


def write_csv_by_hand(path, arrays):
    """CSV writer independent of save_log (so a broken flight can be written)."""
    columns, header = [], []
    for key, value in arrays.items():
        value = value.reshape(value.shape[0], -1)
        columns.append(value)
        header += [key] if key == "t" else [f"{key}_{j}" for j in range(value.shape[1])]
    table = np.column_stack(columns)
    np.savetxt(path, table, delimiter=",", header=",".join(header), comments="", fmt="%.17g")


def test_extra_keys_and_columns_are_ignored_with_one_warning(tmp_path):
    arrays = flight_arrays()
    arrays["battery"] = np.ones(50)
    arrays["gps_fix"] = np.ones(50)
    with pytest.warns(UserWarning) as record:
        log = load_log(write_npz(tmp_path / "a.npz", arrays))
    assert len(record) == 1 and "battery" in str(record[0].message) and "gps_fix" in str(record[0].message)
    assert torch.equal(log.pos, torch.from_numpy(arrays["pos"]))
    write_csv_by_hand(tmp_path / "a.csv", arrays)
    with pytest.warns(UserWarning) as record:
        load_log(tmp_path / "a.csv")
    assert len(record) == 1 and "battery" in str(record[0].message)


def test_save_refuses_to_overwrite(tmp_path):
    log = load_log(write_npz(tmp_path / "a.npz", flight_arrays()))
    with pytest.raises(FileExistsError, match="a.npz"):
        save_log(log, tmp_path / "a.npz")
    save_log(log, tmp_path / "a.npz", overwrite=True)
    with pytest.raises(ValueError, match="path"):
        save_log(log, tmp_path / "a.txt")


def test_load_logs_reads_a_folder_sorted_and_refuses_an_empty_one(tmp_path):
    for name, seed in (("b.npz", 1), ("a.npz", 2)):
        write_npz(tmp_path / name, flight_arrays(seed=seed))
    (tmp_path / "settings.json").write_text("{}")
    logs = load_logs(tmp_path)
    assert [log.source.rsplit("/", 1)[-1] for log in logs] == ["a.npz", "b.npz"]
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="no .*flight log"):
        load_logs(empty)


def test_flight_log_refuses_float32():
    arrays = {k: torch.from_numpy(v) for k, v in flight_arrays().items()}
    arrays["pos"] = arrays["pos"].float()
    with pytest.raises(ValueError, match="pos must be a float64"):
        FlightLog(**arrays, source="memory")


def test_quaternion_from_euler_zxy_is_the_rotation_of_rotation_matrix():
    euler = torch.tensor([[0.4, -2.5, 3.0], [-1.2, 0.1, -0.7]], dtype=torch.float64)
    quat = quaternion_from_euler_zxy(euler).numpy()
    assert np.allclose(Rotation.from_quat(quat).as_matrix(), rotation_matrix(euler).numpy(), atol=1e-12)
    assert math.isclose(float(np.linalg.norm(quat[0])), 1.0, abs_tol=1e-12)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        euler_zxy_from_quaternion(torch.from_numpy(quat))
