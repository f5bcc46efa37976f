"""The network between a lab PC and the server, with its faults: ``fault_proxy.FaultProxy`` (issue 29)."""
