"""The test suite of hild."""
