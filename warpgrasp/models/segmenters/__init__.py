"""Box-prompted segmenters behind one interface (``segment(image, boxes) -> masks, scores``)."""
