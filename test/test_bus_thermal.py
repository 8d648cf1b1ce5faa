"""The heat guard and the repeat log, alone (no bus): when each warns, derates and restores, and how
repeats are summed up."""
import logging

from dcubed_ros.bus.repeat_log import RepeatLog
from dcubed_ros.bus.thermal import DERATE, RESTORE, WARN, ThermalConfig, ThermalGuard


def kinds(events):
    return [(e.kind, e.motor) for e in events]


def test_warns_once_derates_and_restores_with_hysteresis():
    g = ThermalGuard(ThermalConfig(warn_margin_c=10, derate_margin_c=5, hysteresis_c=3))
    limits = {1: 70, 2: 80}
    assert g.update({1: 59, 2: 59}, limits) == [] and g.level() == "ok"
    assert kinds(g.update({1: 60, 2: 60}, limits)) == [(WARN, 1)]
    assert g.update({1: 61}, limits) == [] and g.level() == "warn"  # once per motor
    ev = g.update({1: 65}, limits)
    assert kinds(ev) == [(DERATE, 1)] and ev[0].threshold == 65 and ev[0].limit == 70 and g.level() == "error"
    assert g.update({1: 63}, limits) == []  # within the hysteresis: still derated
    assert kinds(g.update({1: 61}, limits)) == [(RESTORE, 1)]
    assert kinds(g.update({2: 70}, limits)) == [(WARN, 2)]  # its own limit: 80
    assert g.update({1: 58}, limits) == []  # not yet below 60 - 3: still warned, no new warning
    assert g.update({1: 56}, limits) == []
    assert kinds(g.update({1: 60}, limits)) == [(WARN, 1)]  # re-armed after cooling


def test_config_from_parameters():
    cfg = ThermalConfig.from_dict({"poll_hz": 2, "derate_current_ma": 250.0, "unknown": 1})
    assert cfg.poll_hz == 2.0 and cfg.derate_current_ma == 250 and isinstance(cfg.derate_current_ma, int)


def test_repeat_log_sums_up(caplog):
    log = logging.getLogger("test.repeat")
    r = RepeatLog(log, period_s=5.0)
    with caplog.at_level(logging.WARNING, logger="test.repeat"):
        for k in range(500):  # 100 Hz for 5 s
            t = k * 0.01
            r.flush(t)
            r.note("crc", logging.WARNING, f"corrupt packet {k}", t)
        r.flush(5.0)
        r.flush(10.1)  # a quiet period: the kind is forgotten
        r.note("crc", logging.WARNING, "corrupt packet again", 11.0)
    lines = [rec.getMessage() for rec in caplog.records]
    assert lines == ["corrupt packet 0", "corrupt packet 499 (repeated 499 times in the last 5 s)",
                     "corrupt packet again"]
