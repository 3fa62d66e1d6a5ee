"""The `settle bench` figures: simulator, HAL round trip, optimizer and service benchmarks."""
