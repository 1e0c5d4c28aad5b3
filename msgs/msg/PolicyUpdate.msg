# A new policy checkpoint is ready. Published by the finetuner on /athena/policy_updates.

std_msgs/Header header            # stamp: when the checkpoint was saved
string checkpoint_path            # path of the checkpoint file on the finetuner's machine
string checkpoint_id              # content hash of the checkpoint
string dataset                    # dataset it was trained on
bool trained_on_all               # true: every demo of the dataset; false: only retained_ids
string[] retained_ids             # demo episode ids it was trained on (empty if trained_on_all)
string curation_method            # method of the CurationResult that triggered training ("" if none)
uint32 steps                      # optimizer steps taken
float64 final_loss                # training loss at the last step
