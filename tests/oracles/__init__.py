"""The slower twins that check the package's compiled code: plain numpy (and Pinocchio,
ProxSuite, torch autograd) written for clarity, not speed, each held to the code that runs
by a test with a tolerance. Nothing in the package imports them."""
