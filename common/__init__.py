"""hyloc shared library: messages, bus, recording, geometry, NCLT format. Imports nothing of services/."""
