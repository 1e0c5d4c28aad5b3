# State of the simulated robot after each control step (sim_robot -> /sim/status).

builtin_interfaces/Time stamp     # simulation time of the step
string task                       # current task
int64 seed                        # seed of the current reset
uint32 step                       # control steps since the reset
bool teleop_active                # the scripted expert is still publishing actions
uint32 teleop_steps               # actions the scripted expert publishes in total (0: no teleop)
bool success                      # the task's physics success check holds now
