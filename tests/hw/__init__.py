"""Test-only stand-ins for hardware we do not have; each speaks the real wire protocol: a Dynamixel
protocol-2.0 servo bus behind a pseudo-terminal, Joy-Con HID reports, a rosbridge websocket server."""
