"""Drives a Hokuyo laser over SCIP 2.0 with the protocol, a virtual URG-04LX and an async link."""
