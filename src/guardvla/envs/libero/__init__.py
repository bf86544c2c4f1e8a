"""The LIBERO backend (the libero extra): suites spatial, object, goal and 10, with a scripted pick-and-place expert."""
