function loadcase_sums(outfile)
%LOADCASE_SUMS  What MATPOWER's loadcase makes of every file of its data folder, in brief.
%   LOADCASE_SUMS(OUTFILE) writes, for each case file of MATPOWER's data folder, the size
%   of mpc.bus, mpc.gen, mpc.branch and mpc.gencost after loadcase (which runs the file,
%   unit conversions included), the sum of each column's finite entries and the count of
%   its +Inf, -Inf and NaN entries, as JSON. tests/test_mfile.py compares these with what
%   solver.mfile reads. Run from the repository root (Octave, MATPOWER on the path):
%     octave --no-gui -q --eval "addpath(...); loadcase_sums('tests/matpower_reference/loadcase.json')"
files = dir(fullfile(fileparts(which('case9')), 'case*.m'));
out = struct();
for k = 1:numel(files)
  name = files(k).name(1:end-2);
  rec = struct();
  try
    mpc = loadcase(name);
    for f = {'bus', 'gen', 'branch', 'gencost'}
      if isfield(mpc, f{1})
        m = mpc.(f{1});
        fin = m;
        fin(~isfinite(fin)) = 0;
        s = struct();
        s.shape = size(m);
        s.sum = sum(fin, 1);
        s.pinf = sum(m == Inf, 1);
        s.ninf = sum(m == -Inf, 1);
        s.nan = sum(isnan(m), 1);
        rec.(f{1}) = s;
      end
    end
    rec.baseMVA = mpc.baseMVA;
  catch err
    rec.error = err.message;
  end
  out.(name) = rec;
end
fid = fopen(outfile, 'w');
fputs(fid, jsonencode(out));
fclose(fid);
end
