"""Model side: batches, the SSL-Lanes baseline, pretext tasks, training, evaluation."""
