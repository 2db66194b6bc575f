

def test_warn_every_logs_a_repeating_fault_once_per_period_and_says_what_it_left_out(caplog):
    from shared.fakebus import FakeBus
    from shared.service import Service
    from shared.settings import ServiceSettings

    svc = Service("probe", ServiceSettings(), FakeBus())
    with caplog.at_level("WARNING", logger="cabbage.probe"):
        for i in range(5):
            svc.warn_every("k", 60.0, "fault %d", i)
        svc.warn_every("other", 60.0, "another fault")
        svc._quiet["k"][0] -= 61.0  # the period has passed
        svc.warn_every("k", 60.0, "fault %d", 5)
    msgs = [r.getMessage() for r in caplog.records]
    assert msgs == ["fault 0", "another fault", "fault 5 (4 more like it in the last 60 s not logged)"]
