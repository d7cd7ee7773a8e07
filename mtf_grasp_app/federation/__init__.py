"""What a run needs beside Flower's loop: robots, runners, results, faults, delivery, logs."""
