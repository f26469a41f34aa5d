"""Protocol version of the sim/detector/trainer wire format.

Bumped whenever a request or response changes shape, so a trainer can refuse a
server that speaks another dialect instead of failing deep inside a step.
"""

PROTOCOL_VERSION = "1.0"

try:
    from importlib.metadata import PackageNotFoundError, version

    PACKAGE_VERSION = version("chaser")
except PackageNotFoundError:  # running from a source tree that was never installed
    PACKAGE_VERSION = "0.0.0+source"
