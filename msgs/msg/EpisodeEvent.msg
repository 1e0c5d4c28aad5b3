# Something happened to an episode bag. Published by the recorder and the labeler on
# /athena/episodes (reliable, transient_local).

# a demonstration (teleoperated or scripted)
string KIND_DEMO='demo'
# a closed-loop policy rollout
string KIND_ROLLOUT='rollout'

# recording began
string EVENT_STARTED='started'
# recording stopped and the bag is complete on disk
string EVENT_SAVED='saved'
# recording stopped and the bag was removed
string EVENT_DISCARDED='discarded'
# a rollout label was written into the bag's custom_data
string EVENT_LABELED='labeled'

string episode_id                 # unique id, also the bag directory name
string dataset                    # dataset name, the directory under the bag root
string task                       # task string, e.g. transfer_cube
string kind                       # KIND_DEMO or KIND_ROLLOUT
string event                      # one of the EVENT_* constants
string path                       # bag directory on the recorder's machine
uint32 length                     # number of samples (action steps) recorded so far
builtin_interfaces/Time stamp     # when the event happened
