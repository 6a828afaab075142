"""The training run: its options, a new or resumed run's settings, the loop."""
