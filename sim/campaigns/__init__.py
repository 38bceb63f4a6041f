"""The test campaigns: the network fault rows (faults.py), seeds and sweeps over them in
parallel (campaign.py), hostile messages during a run (fuzz.py), and the reliability campaign
over every fault and attack class (reliability.py)."""
