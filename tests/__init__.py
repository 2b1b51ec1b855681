"""The test suite; its folders mirror the package (tests.backends tests backends/ ...)."""
