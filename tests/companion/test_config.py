"""Config from the launcher's scenarios, and the health view accepting the FMU's own types."""

from companion.config import CORRIDOR_CLEARANCE_M, FMU_GF_MARGIN_M, SwarmConfig
from companion.health import Health, Sigma, as_health
from companion.mission import build_mission


def test_config_from_builtin_scenario() -> None:
    from swarm_sitl.scenario import load_scenario

    sc = load_scenario("conops-motor-fault")
    cfg = SwarmConfig.from_scenario(sc)
    assert cfg.agents == tuple(range(sc.agents.count))
    assert cfg.mission.cell == sc.area.cell_m and cfg.mission.sectors == sc.sector_count
    assert cfg.fsm.search_alt_m == sc.camera.altitude_m
    assert len(cfg.targets) == len(sc.target_positions())
    assert cfg.homes[0] == tuple(sc.homes()[0])
    m = build_mission(cfg.mission)
    assert m.cells_total > 0 and len(m.search_task_ids()) == sc.sector_count and m.relay_task_ids()


def test_as_health_accepts_fmu_health_vector_names_and_ints() -> None:
    from fmu_gateway.health import Sigma as FmuSigma
    from swarm_proto.health import HealthVector

    v = HealthVector(FmuSigma.NOMINAL, FmuSigma.DEGRADED, FmuSigma.NOMINAL)
    assert as_health(v) == Health(Sigma.NOMINAL, Sigma.DEGRADED, Sigma.NOMINAL)
    assert as_health(["FAILED", "NOMINAL", "NOMINAL"]).nav == Sigma.FAILED
    assert as_health((0, 0, 2)).worst == Sigma.FAILED and not as_health((0, 0, 2)).nominal


def test_rtb_corridors_stay_under_the_geofence_ceiling() -> None:
    from fmu_gateway.params import FmuParams
    from swarm_sitl.scenario import load_scenario, with_agents

    assert FMU_GF_MARGIN_M == FmuParams().FMU_GF_MARGIN  # the companion's copy of the FMU's default

    for n in (4, 8, 12):
        sc = with_agents(load_scenario("conops-motor-fault"), n)
        cfg = SwarmConfig.from_scenario(sc)
        top = cfg.fsm.corridor_alt(n - 1)
        # below the FMU's C_fence breach band (FMU_GF_MARGIN under the ceiling) by the altitude-hold clearance
        assert top <= sc.geofence.alt_max_m - FmuParams().FMU_GF_MARGIN - CORRIDOR_CLEARANCE_M + 1e-9
        assert cfg.fsm.rtb_step_m >= 2.0 and cfg.fsm.corridor_alt(0) == sc.camera.altitude_m + 5.0
    assert SwarmConfig.from_scenario(with_agents(load_scenario("conops-motor-fault"), 4)).fsm.rtb_step_m == 5.0
