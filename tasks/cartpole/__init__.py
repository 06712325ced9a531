"""Cart-pole: swing a pole up from hanging and balance it over the cart's goal position."""
