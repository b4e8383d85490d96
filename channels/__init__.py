"""Messages, key expressions, the Zenoh session factory, link models and fault injection."""
