"""The metrics service: same result whatever the arrival order of forecasts and observations."""

import numpy as np

from ems_metrics.kpis import district_kpis
from ems_metrics.service import MetricsService

B, H, T = 3, 4, 40


def _feed(late: bool, v_f: int):
    rng = np.random.default_rng(1)
    load, solar = rng.uniform(0.5, 2, (T, B)), rng.uniform(0, 1, (T, B))
    battery = rng.uniform(-0.5, 0.5, (T, B))
    price, carbon = rng.uniform(0.1, 0.5, T), rng.uniform(0.1, 0.3, T)
    svc = MetricsService(H, end_step=T)
    forecasts = {
        o: (load - solar)[np.arange(o, o + H + v_f - 1) % T].T
        + rng.normal(0, 0.1, (B, H + v_f - 1))
        for o in range(1, T, v_f)
    }
    for k in range(1, T + 1):
        if not late and k in forecasts:
            svc.on_forecast(k, k + v_f, forecasts[k])
        svc.on_observation(
            k,
            load[k - 1] - solar[k - 1] + battery[k - 1],
            load[k - 1],
            solar[k - 1],
            price[k - 1],
            carbon[k - 1],
        )
        if late and k in forecasts:  # the forecast comes after the observation carrying hour k
            svc.on_forecast(k, k + v_f, forecasts[k])
    return svc.report(), (load, solar, battery, price, carbon, forecasts)


def test_order_does_not_matter_and_kpis_match_batch():
    for v_f in (1, 3):
        early, (load, solar, battery, price, carbon, forecasts) = _feed(False, v_f)
        late, _ = _feed(True, v_f)
        assert early.keys() == late.keys()
        for key in early:
            assert np.isclose(early[key], late[key], rtol=1e-12, atol=1e-15), key
        batch = district_kpis(load - solar + battery, load - solar, price, carbon)
        assert np.isclose(early["score"], batch["score"], rtol=1e-12)
        # MAE by hand over the issued forecasts, scored on their targets inside the data
        errors = [
            np.abs(f[:, : T - o] - (load - solar)[o : o + f.shape[1]].T).mean()
            for o, f in forecasts.items()
        ]
        assert np.isclose(early["issued_mae"], np.mean(errors), rtol=1e-12)
