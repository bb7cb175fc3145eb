"""Dynamixel MX-64AT (Protocol 1.0) in current control: codec, driver, model, simulators."""
