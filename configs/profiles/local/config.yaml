# Local runs (the default): all cores of this machine, keep going past a failed mesh.
cores: all
keep-going: true
rerun-incomplete: true
printshellcmds: true
