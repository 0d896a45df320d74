"""emts.envs.metadrive_speedups: the same simulation as stock MetaDrive, bit for bit.

Each case drives one paper-protocol episode three times from the same seed with the same action
sequence: stock, with the speedups, stock again. The two stock runs agreeing shows the episode is
reproducible at all (else the comparison would prove nothing); the speedup run must then give
exactly the same position, heading and speed of every vehicle at every step, the same observation,
rewards and endings (an episode that ends goes on with the next seed, for 250 steps in all).
"""

from __future__ import annotations

import numpy as np
import pytest

from emts.envs import metadrive_speedups
from emts.envs.scenarios import make_env

STEPS = 250


def drive(env, seed: int, fast: bool) -> list[tuple]:
    env.reset(seed=seed)  # builds MetaDrive on the first call (which installs the speedups)
    if fast:
        metadrive_speedups.install()
    else:
        metadrive_speedups.uninstall()
    env.reset(seed=seed)
    rng = np.random.default_rng(7)
    trace = []
    engine = env.unwrapped._md.engine
    for _ in range(STEPS):
        action = np.array([0.3 + 0.5 * rng.random(), 0.15 * rng.standard_normal()])
        obs, reward, terminated, truncated, info = env.step(action)
        vehicles = engine.get_objects(lambda o: hasattr(o, "navigation")).values()  # names are random: sort by state
        state = sorted((*map(float, v.position), float(v.heading_theta), float(v.speed)) for v in vehicles)
        trace.append((reward, hash(obs.tobytes()), terminated, truncated, info["crash"], info["out_of_road"],
                      info["route_completion"], tuple(state)))
        if terminated or truncated:  # the next map, so the trace covers STEPS steps
            seed += 1
            env.reset(seed=seed)
    return trace


@pytest.mark.parametrize("scenario", ["highway", "intersection"])
def test_speedups_leave_every_vehicle_where_stock_metadrive_puts_it(scenario):
    env = make_env(scenario, protocol="paper")
    try:
        stock = drive(env, seed=3, fast=False)
        fast = drive(env, seed=3, fast=True)
        again = drive(env, seed=3, fast=False)
    finally:
        env.close()
        metadrive_speedups.install()
    assert stock == again, "stock MetaDrive does not reproduce this episode; the comparison means nothing"
    assert len(stock[0][-1]) >= 10, "too little traffic to test the traffic code"
    assert len(fast) == len(stock)
    for t, (a, b) in enumerate(zip(stock, fast)):
        assert a == b, f"step {t}: the speedups changed the simulation"


def test_install_and_uninstall_swap_the_functions_back():
    from metadrive.component.lane.abs_lane import AbstractLane
    from metadrive.component.vehicle.base_vehicle import BaseVehicle

    metadrive_speedups.install()
    fast = BaseVehicle.__dict__["after_step"], AbstractLane.__dict__["is_previous_lane_of"]
    metadrive_speedups.uninstall()
    stock = BaseVehicle.__dict__["after_step"], AbstractLane.__dict__["is_previous_lane_of"]
    assert not metadrive_speedups.installed() and all(f is not s for f, s in zip(fast, stock))
    assert stock[0].__module__.startswith("metadrive")
    for owner, name, _ in metadrive_speedups._targets().values():  # every replaced function is MetaDrive's again
        fn = owner.__dict__[name]
        assert getattr(fn, "__func__", fn).__module__.startswith("metadrive"), name
    metadrive_speedups.install()
    metadrive_speedups.install()  # idempotent: the stock functions are kept, not the fast ones
    metadrive_speedups.uninstall()
    assert BaseVehicle.__dict__["after_step"] is stock[0]
    metadrive_speedups.install()


def test_wrap_to_pi_is_the_stock_value_and_type_bit_for_bit():
    metadrive_speedups.install()  # idempotent; keeps MetaDrive's own function in _STOCK
    stock = metadrive_speedups._STOCK["wrap_to_pi"]
    assert stock.__module__ == "metadrive.utils.math"
    rng = np.random.default_rng(0)
    edges = [0.0, -0.0, np.pi, -np.pi, 2 * np.pi, -2 * np.pi, 3 * np.pi, np.nextafter(np.pi, 4.0),
             np.nextafter(np.pi, 0.0), 1e-300, -1e-300, 1e6 + 0.1, -7.5e5, float("nan")]
    values = edges + list(rng.uniform(-20.0, 20.0, 2000)) + list(rng.normal(0.0, 1e4, 500))
    for v in values:
        for x in (float(v), np.float64(v)):
            want, got = stock(x), metadrive_speedups._wrap_to_pi(x)
            assert type(got) is type(want), (x, type(got), type(want))
            assert np.float64(got).tobytes() == np.float64(want).tobytes(), (x, got, want)
    arr = rng.uniform(-10.0, 10.0, 16)  # arrays go to the stock function
    assert np.array_equal(metadrive_speedups._wrap_to_pi(arr.copy()), stock(arr.copy()))
