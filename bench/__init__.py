"""The research benchmark of SE-VLN (`sevln bench`): an HTTP robot and an in-process runner over the text
worlds, reports and plots, performance and load figures, and the paper's experiments in shape."""
