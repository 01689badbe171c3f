"""The physics of the NPS G-12 parachute model (Eqns 1-18)."""
