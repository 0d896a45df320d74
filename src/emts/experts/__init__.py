"""Expert drivers, their demonstrations and their intention encoders."""
