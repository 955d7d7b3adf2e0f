"""Test session set-up: 64-bit JAX (the physics and gradient checks run in float64) and a
compilation cache of the session's own, as the command line sets them."""

import jaxchute

jaxchute.configure()
