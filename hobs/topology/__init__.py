"""The neighbour graph at run time: the timeline agents read and the controller that writes it."""
