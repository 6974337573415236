"""The public ops: dilated and deformable propagation, their multi-scale schedule, affinity
normalisation and the nn.Module wrappers. Each op checks its arguments once (spec.contract) and
hands them to the backend that backends.registry chooses."""
