"""Examples of using cegt from outside: drivers of your own (docs/policies.md)."""
