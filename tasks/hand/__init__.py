"""Hand: a four-finger hand reorients a cube to a goal orientation."""
