# Progress of one trajectory optimisation run, published by the planner on /dcubed/progress.

# Stamp of this report; frame_id unused.
std_msgs/Header header
# Task being optimised, e.g. "folding".
string task
# Optimisation method, "dcubed" or a baseline name.
string method
# Current optimisation step (0-based), e.g. the reverse-diffusion step or CEM iteration.
int32 step
# Number of steps the run will take.
int32 total_steps
# Simulator rollouts evaluated so far.
int64 evaluations
# Lowest cost found so far (Sinkhorn distance between final particles and the goal).
float64 best_cost
# Cost of the best candidate of the current step.
float64 current_cost
# max(0, (d0 - best_cost) / d0), where d0 is the cost of the initial state.
float64 normalised_improvement
# Wall-clock seconds since the run started.
float64 elapsed_s
