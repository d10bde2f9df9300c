"""IO drivers of hild: the IO contract, the python-can driver and the CAN codec built from the DBC."""
