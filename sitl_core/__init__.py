"""sitl_core: runtime mechanism shared by the parts, no policy: datagram links (`links`), the signed MAVLink
endpoint (`mav`), clocks, key files, and the SMI transport (`smi_bus`, `localbus`, `secoc`, `smi_endpoint`)."""
