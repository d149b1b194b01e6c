"""fmu_gateway: the Safety Monitor (FMU) of one agent — see docs/safety_monitor.md.

The SMI it speaks: `swarm_proto.smi` (smi.dbc, codec), `sitl_core.secoc`/`smi_bus`/`smi_endpoint` (transport).
Pure safety logic: health (H_i from Table IV), contracts (C_prop, C_nav, C_comm, SCM watchdog).
Components: monitor.SafetyMonitor, gateway.LockFilterGateway; `python -m fmu_gateway`. The SCM's end of the
SMI is `companion.smi_port.ScmPort`.
"""
