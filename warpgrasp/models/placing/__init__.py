"""Relational placement by interaction warping (METHOD.md §3b): one demonstration of a child
object placed on a parent, carried over to new instances of both."""
