"""The suction cup's two lips, by name: the outer one (the whole cup) and the inner one."""
LARGE, SMALL = "large", "small"
CUPS = (LARGE, SMALL)
