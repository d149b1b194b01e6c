"""fmu_gateway: the Safety Monitor (FMU) of one agent — see docs/safety_monitor.md.

The SMI it speaks: `swarm_proto.smi` (smi.dbc, codec), `sitl_core.secoc`/`smi_bus`/`smi_endpoint` (transport).
Pure safety logic: health (H_i from Table IV), contracts (C_prop, C_nav, C_comm, SCM watchdog).
Components: monitor.SafetyMonitor, scm_port.ScmPort, gateway.LockFilterGateway; `python -m fmu_gateway`.
"""
