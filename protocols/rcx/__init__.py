"""The LEGO RCX's contracts: the NQC bridge's variable map (:mod:`protocols.rcx.bridge_map`) and the ``.rcx`` file format (:mod:`protocols.rcx.rcxfile`)."""
