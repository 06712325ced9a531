"""Walker: a planar biped that stands up tall and walks at a commanded speed."""
