<!DOCTYPE PickedPoints>
<PickedPoints>
 <DocumentData>
  <DataFileName name=""/>
 </DocumentData>
 <point x="20.751840" y="-129.574589" z="123.430046" active="1" name="chin"/>
 <point x="1.504740" y="-81.878618" z="116.530796" active="1" name="mouth_left"/>
 <point x="50.606703" y="-86.951267" z="127.567050" active="1" name="mouth_right"/>
 <point x="27.994212" y="-49.549025" z="133.087975" active="1" name="nose_tip"/>
 <point x="-0.644150" y="-14.425983" z="79.746137" active="1" name="left_eye_left"/>
 <point x="22.874754" y="-19.237863" z="99.720863" active="1" name="left_eye_right"/>
 <point x="38.054135" y="-17.361743" z="109.059082" active="1" name="nose_bridge"/>
 <point x="53.255243" y="-22.122911" z="106.996443" active="1" name="right_eye_left"/>
 <point x="82.811476" y="-23.577059" z="100.389566" active="1" name="right_eye_right"/>
</PickedPoints>
