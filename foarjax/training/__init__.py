"""Training: the jitted step, optimizer and EMA, batches, the loop, its reports."""
